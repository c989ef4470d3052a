"""Code as policies: the allow-list, the limited child process, the CLI and the model step."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from selfrevision.engines import Generation
from selfrevision.sim.code_policy import extract_code, policy_prompt, write_policy_code
from selfrevision.sim.evaluation import run_cases
from selfrevision.sim.sandbox import CHILD_SCRIPT, check_code, run_policy_code
from selfrevision.sim.scenes import build_cases
from selfrevision.sim.world import BlockWorld
from tests.fixtures.sim import FIXTURES, CannedEngine, fast_config

X_CODE = """moves = [("pink block", [0.2, 0.8]), ("brown block", [0.8, 0.8]), ("purple block", [0.5, 0.5]),
         ("red block", [0.8, 0.2]), ("orange block", [0.35, 0.35]), ("blue block", [0.2, 0.2])]
for name, uv in moves:
    pick_place(name, denormalize_xy(uv))
say("X done")
"""


def _config():
    config = fast_config()
    config.sandbox.cpu_s, config.sandbox.wall_s, config.sandbox.memory_mb = 1, 8.0, 128
    return config


@pytest.mark.parametrize("code, reason", [
    ("import os\nos.system('ls')", "Import is not allowed"),
    ("from os import path", "ImportFrom is not allowed"),
    ("open('/etc/passwd')", "the name 'open' is not allowed"),
    ("x = ().__class__.__bases__[0].__subclasses__()", "the attribute '__class__' is not allowed"),
    ("getattr(get_obj_names, 'x')", "the name 'getattr' is not allowed"),
    ("eval('1 + 1')", "the name 'eval' is not allowed"),
    ("exec('x = 1')", "the name 'exec' is not allowed"),
    ("globals()", "the name 'globals' is not allowed"),
    ("g = (i for i in [1])\nf = g.gi_frame.f_back", "the attribute 'gi_frame' is not allowed"),
    ("'{0.__class__}'.format(1)", "the attribute 'format' is not allowed"),
    ("_secret = 1", "the name '_secret' is not allowed"),
    ("class A:\n    pass", "ClassDef is not allowed"),
    ("try:\n    x = 1\nexcept Exception:\n    pass", "Try is not allowed"),
    ("def f(:", "syntax error"),
])
def test_allow_list_rejects(code, reason):
    assert any(reason in p for p in check_code(code))


def test_allow_list_accepts_ordinary_policy_code():
    code = ("names = sorted(get_obj_names(), key=lambda n: get_obj_pos(n)[0])\n"
            "spots = {n: denormalize_xy([0.1 * i, 0.5]) for i, n in enumerate(names)}\n"
            "total = sum(len(n) for n in names)\nprint(f'{total} letters', names[0].upper())\n")
    assert check_code(code) == []


@pytest.mark.timeout(120)
def test_runaway_code_is_stopped_and_the_evaluation_goes_on(tmp_path):
    config = _config()
    case = next(c for c in build_cases(config) if c.case_id == "blocks6_0/x")
    codes = [
        "import os",
        "open('x.txt', 'w')",
        "x = ().__class__.__subclasses__()",
        "getattr(1, 'real')",
        "eval('2')",
        "while True:\n    pass",
        "blocks = []\nwhile True:\n    blocks.append('x' * 10000000)",
        "pick_place('red block', denormalize_xy([0.5, 0.5]))\npick_place('unicorn block', (0, 0))",
        X_CODE,
    ]
    records = run_cases([case] * len(codes), ["(plan)"] * len(codes), config, tmp_path, codes=codes)
    errors = [r["error"] for r in records]
    for error in errors[:5]:
        assert error.startswith("rejected:")
    assert "time limit" in errors[5]  # CPU seconds, or the wall budget on a busy machine
    assert "MemoryError" in errors[6]
    assert "unknown object 'unicorn block'" in errors[7] and records[7]["steps"][0]["ok"]
    assert records[7]["final_positions"]["red block"] == pytest.approx((0.5, 0.5), abs=0.02)  # its step stayed
    assert not any(r["success"] for r in records[:8])
    assert records[8]["success"] and records[8]["output"] == ["X done"] and records[8]["executor"] == "code"


@pytest.mark.parametrize("code, error", [
    ("import os", "ImportError"),  # no __import__ among the child's builtins
    ("open('f.txt', 'w')", "NameError"),
    ("x = ' ' * 10 ** 9", "MemoryError"),  # the address-space limit
])
@pytest.mark.timeout(90)
def test_the_child_process_limits_hold_without_the_allow_list(code, error, tmp_path):
    proc = subprocess.run([sys.executable, "-I", "-S", str(CHILD_SCRIPT), "1", "128"], cwd=tmp_path, env={},
                          input=json.dumps({"code": code}) + "\n", capture_output=True, text=True, timeout=60)
    message = json.loads(proc.stdout.splitlines()[-1])
    assert message["op"] == "error" and message["error"].startswith(error)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.timeout(90)
def test_sandbox_limits_primitive_calls():
    config = _config()
    config.sandbox.max_calls = 20
    with BlockWorld(config.world) as world:
        world.reset(build_cases(config)[0].blocks)
        result = run_policy_code("while True:\n    say('hi')", world, config.sandbox)
    assert not result.ok and result.error == "more than 20 primitive calls"


@pytest.mark.timeout(240)
def test_cli_prints_one_json_object():
    proc = subprocess.run(
        [sys.executable, "-m", "selfrevision.sim.sandbox", str(FIXTURES / "policy_line.py"),
         "world.camera.width=64", "world.camera.height=48"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert set(result) >= {"ok", "error", "steps", "final_positions"}
    assert result["ok"] and result["error"] is None and len(result["steps"]) == 6
    assert all(v == pytest.approx(0.2, abs=0.02) for _, v in result["final_positions"].values())
    assert result["output"] == ["lined up 6 blocks"]
    missing = subprocess.run([sys.executable, "-m", "selfrevision.sim.sandbox", "no-such-file.py"],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and missing.stdout == ""


@pytest.mark.timeout(120)
def test_a_model_writes_the_code_then_it_runs(tmp_path):
    config = _config()
    case = next(c for c in build_cases(config) if c.case_id == "blocks6_0/x")
    plan = (FIXTURES / "x_plan_blocks6_0.txt").read_text()
    engine = CannedEngine(lambda prompt: f"Here is the code.\n```python\n{X_CODE}```\nDone."
                          if "Move the pink block" in prompt else Generation("", 0, 0, "error", "boom"))
    codes = write_policy_code(engine, [case, case], [plan, "nothing"], config.code_policy)
    prompt = policy_prompt(case, plan)
    assert "Objects on the table: red block, orange block, pink block" in prompt and plan.strip() in prompt
    assert "pick_place(name, (x, y))" in prompt and case.user_input in prompt
    assert codes[0].code.strip() == X_CODE.strip() and codes[1].code is None
    good, failed = run_cases([case, case], [plan, "nothing"], config, tmp_path, codes=codes)
    assert good["success"] and good["code"].strip() == X_CODE.strip()
    assert failed["error"] == "code generation failed: boom" and not failed["success"]


def test_code_extraction():
    assert extract_code("```py\nsay('a')\n```") == "say('a')"
    assert extract_code("<code>say('b')</code>") == "say('b')"
    assert extract_code("say('c')\n") == "say('c')"
