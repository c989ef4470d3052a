"""conf/paper/: the presets validate, send the authors' prompts verbatim and run end to end.

The expected prompt texts are ``tests/fixtures/authors_prompts.json``: the published code's
prompts (chan0park/SelfReVision, src/, the commit it names) rendered for a fixed set of values.
The runs use the tiny local Qwen2.5-VL for every model that plans and a scripted OpenAI-compatible
server on 127.0.0.1 for GPT-4o (the judge, the image filter and goal generation).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from pipelines.distill_job import run_distill
from pipelines.evaluate_job import run_evaluation
from pipelines.prepare_job import run_prepare
from pipelines.train_job import run_train
from selfrevision.config import load_config
from selfrevision.distill import LoopExample, run_examples_lockstep
from selfrevision.distill.config import DistillConfig
from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.io import read_shards
from selfrevision.paths import REPO_ROOT
from selfrevision.prepare.config import PrepareConfig
from selfrevision.prompts import get_prompt
from selfrevision.runtime import run_job
from selfrevision.sim.config import SceneSpec
from selfrevision.sim.scenes import build_cases
from selfrevision.train.config import TrainConfig
from selfrevision.train.data import prompt_spec
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest
from tests.fakes.scripted_engine import ScriptedEngine
from tests.test_evaluate_job import make_distill_run

PAPER = REPO_ROOT / "conf" / "paper"
FIXTURE = json.loads((REPO_ROOT / "tests" / "fixtures" / "authors_prompts.json").read_text())
VALUES = FIXTURE["values"]
EXPECTED = {pid: entry["text"] for pid, entry in FIXTURE["prompts"].items()}
SCHEMAS = {"distill": DistillConfig, "evaluate": EvaluateConfig, "judge-study": EvaluateConfig,
           "blocks": EvaluateConfig, "traces": EvaluateConfig, "train": TrainConfig, "prepare": PrepareConfig}
TINY = "models=[{name: tiny, path: 'tiny:qwen2_5_vl', engine: transformers, num_cpus: 0.5}]"


def preset(name: str, *args: str):
    return load_config(SCHEMAS[name], PAPER / f"{name}.yaml", ["wandb.mode=disabled", *args])


def resolved_config(job: str, schema, *args: str) -> dict:
    """The config ``python jobs/<job>.py ... print_config=true`` prints (the job's own loading path)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert run_job(job, schema, run_distill, [*args, "print_config=true"]) == 0
    return yaml.safe_load(out.getvalue())


# --- prompts --------------------------------------------------------------------------------


@pytest.mark.parametrize("prompt_id", sorted(EXPECTED))
def test_authors_templates_render_the_published_texts(prompt_id):
    template = get_prompt(prompt_id)
    assert template.render(**{f: VALUES[f] for f in template.fields}) == EXPECTED[prompt_id]


@pytest.mark.parametrize("name, family", [("distill", "authors-v1"), ("blocks", "authors-blocks-v1")])
def test_paper_loops_send_the_authors_system_turn_and_prompts(name, family):
    cfg = preset(name)
    loop = cfg.loop if name == "distill" else cfg.embodied.loop
    loop = loop.model_copy(update={"revisions_per_round": 1, "max_rounds": 1})
    engine = ScriptedEngine({
        "initial_plan": f"<plan>{VALUES['current_plan']}</plan>",
        "critique": f"<critic>{VALUES['criticism']}</critic>",
        "revise": f"<plan>{VALUES['revised_plan']}</plan>",
        "verify": "yes",
    })
    items = VALUES["items"] if name == "blocks" else None
    example = LoopExample("e", Image.new("RGB", (56, 56), (90, 90, 90)), VALUES["user_input"], items)
    (result,) = run_examples_lockstep(engine, [example], loop)
    assert result.stages == ["initial_plan", "critique", "revise", "verify_p0"]
    for call, stage in zip(engine.calls, ["initial_plan", "critique", "revise", "verify"], strict=True):
        system, user = call.messages
        assert system == {"role": "system", "content": EXPECTED["system@authors-v1"]}
        assert [p["type"] for p in user["content"]] == ["image", "text"]  # as the published Qwen calls
        assert call.prompt == EXPECTED[f"{stage}@{family}"]


def test_the_system_turn_replaces_qwens_default_and_joins_gemmas_first_user_turn(tiny_qwen_path, tiny_gemma_path):
    from transformers import AutoProcessor

    system = EXPECTED["system@authors-v1"]
    messages = [{"role": "system", "content": system}, {"role": "user", "content": [{"type": "text", "text": "Hi"}]}]
    qwen = AutoProcessor.from_pretrained(tiny_qwen_path).apply_chat_template(messages, tokenize=False,
                                                                             add_generation_prompt=True)
    assert qwen.startswith(f"<|im_start|>system\n{system}<|im_end|>") and "helpful assistant." not in qwen
    gemma = AutoProcessor.from_pretrained(tiny_gemma_path).apply_chat_template(messages, tokenize=False,
                                                                               add_generation_prompt=True)
    assert f"<start_of_turn>user\n{system}\n\nHi<end_of_turn>" in gemma


# --- configuration --------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_every_preset_validates(name):
    assert preset(name).output_dir


def test_every_preset_is_tested():
    assert sorted(path.stem for path in PAPER.glob("*.yaml")) == sorted(SCHEMAS)


def test_the_distill_preset_is_the_published_early_stop_loop():
    loop = preset("distill").loop
    assert (loop.strategy, loop.revisions_per_round, loop.max_rounds, loop.early_stop) == ("crv_reference", 2, 5,
                                                                                           True)
    assert (loop.parsing, loop.p0_retries, loop.system_prompt) == ("reference", 4, "system@authors-v1")
    assert (loop.temperature, loop.temperature_increment, loop.top_p, loop.max_tokens) == (0.5, 0.0, 0.92, 500)


def test_strategy_defaults_apply_through_the_job():
    """conf/distill.yaml pins no M, so crv_reference gets its own M=3 and crv the paper's 2."""
    assert resolved_config("distill", DistillConfig, "loop.strategy=crv_reference")["loop"]["revisions_per_round"] == 3
    assert resolved_config("distill", DistillConfig)["loop"]["revisions_per_round"] == 2
    assert resolved_config("distill", DistillConfig, "loop.parsing=reference")["loop"]["p0_retries"] == 4
    for path in (REPO_ROOT / "conf").glob("distill*.yaml"):
        loop = yaml.safe_load(path.read_text()).get("loop") or {}
        assert not {"revisions_per_round", "p0_retries"} & set(loop), path


# The scenes of the authors' validation-data/block_eval.csv (chan0park/SelfReVision, commit 3aaadda):
# image name -> its items list, in the listed order.
PUBLISHED_BLOCK_SCENES = {
    "place-blocks_0": "red block, yellow block, pink block, blue block, and green block",
    "place-blocks_1": "pink block, blue block, green block, red block, and yellow block",
    "place-blocks_2": "blue block, pink block, green block, red block, and yellow block",
    "place-blocks_3": "green block, blue block, yellow block, red block, and pink block",
    "place-blocks_8_4": "gray block, pink block, yellow block, red block, brown block, orange block, green block, "
                        "and purple block.",
}


def test_blocks_preset_scenes_are_the_published_block_images():
    cfg = preset("blocks").embodied
    scenes = {s.name: s for s in cfg.scenes}
    assert set(scenes) == set(PUBLISHED_BLOCK_SCENES)
    for name, items in PUBLISHED_BLOCK_SCENES.items():
        colours = [piece.split()[-2] for piece in items.rstrip(".").replace(", and ", ", ").split(", ")]
        assert scenes[name].colours == colours and scenes[name].n_blocks == len(colours)
    for case in build_cases(cfg.model_copy(update={"goals": ["x"]})):  # the world has those blocks, in that order
        assert case.items == PUBLISHED_BLOCK_SCENES[case.scene.name].rstrip(".")
    with pytest.raises(ValueError, match="colours"):
        SceneSpec(name="s", n_blocks=2, colours=["red", "teal"])
    with pytest.raises(ValueError, match="colours"):
        SceneSpec(name="s", n_blocks=3, colours=["red", "blue"])
    assert cfg.loop.max_tokens == 500  # an 8-block plan fits
    assert EvaluateConfig().embodied.loop.max_tokens == 500
    assert load_config(EvaluateConfig, REPO_ROOT / "conf" / "evaluate.yaml", []).embodied.loop.max_tokens == 500


def test_train_preset_sends_the_authors_system_turn():
    spec = prompt_spec(preset("train").data)
    assert spec.system_prompt == EXPECTED["system@authors-v1"] and spec.prompt_format == "bare_request"


# --- runs at limit=2 ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("pairs")
    with open(folder / "requests.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image", "request"])
        for i in range(3):
            Image.new("RGB", (64, 48), (40 * i, 120, 200)).save(folder / f"scene{i}.png")
            writer.writerow([f"scene{i}.png", f"Put cup {i} in the sink."])
    return folder


@pytest.mark.slow
@pytest.mark.timeout(540)
def test_distill_then_train_presets_run_at_limit_2(ray_local, pairs, tmp_path):
    out = tmp_path / "runs"
    args = [f"config={PAPER / 'distill.yaml'}", f"input={pairs}", "limit=2", f"output_dir={out}", "run_name=d",
            "wandb.mode=disabled", TINY, "loop.max_tokens=8", "loop.verify.max_tokens=4", "examples_per_batch=2",
            "ray.task_num_cpus=0.1"]
    assert run_job("distill", DistillConfig, run_distill, args) == 0
    rows = read_shards(str(out / "d" / "tiny" / "shards")).to_pylist()
    assert len(rows) == 2 and all(r["error"] is None for r in rows)
    for row in rows:
        trace = json.loads(row["trace"])
        assert trace[0]["prompt_id"] == "initial_plan@authors-v1"
        # a random-weight model's p0 never parses: five greedy tries, as published
        assert [s["stage"] for s in trace[:5]] == ["initial_plan"] * 5 and trace[5]["stage"] == "critique"

    train = [f"config={PAPER / 'train.yaml'}", f"input={out / 'd'}", "limit=2", f"output_dir={out}", "run_name=t",
             "wandb.mode=disabled", "model={name: tiny, path: 'tiny:qwen2_5_vl'}", "data.dev_size=1",
             "optim.max_steps=1", "optim.learning_rates=[1.0e-5]", "optim.gradient_checkpointing=false",
             "scaling.use_gpu=false", "scaling.cpus_per_worker=0.5"]
    assert run_job("train", TrainConfig, run_train, train) == 0
    summary = json.loads((out / "t" / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["steps"] == 1


def judge_reply(request: RecordedRequest) -> str:
    """Strict JSON from the "judge": Overall names Plan A, Coverage says "Plan A" (a tie when read
    as published), and one reply is chatter around the JSON (unparsed when read as published)."""
    text = request.texts()[0]
    labels = {"Coverage": "Plan A", "Ordering": "B", "Completeness": "Tie", "Image-Grounded": "a", "Overall": "A"}
    reply = json.dumps({k: v for c, v in labels.items() for k in (c, f"{c}_Explanation")} | labels)
    return f"Sure: {reply}" if "cup 1" in text else reply


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_evaluate_preset_judges_as_the_published_judge(tmp_path, monkeypatch):
    run = make_distill_run(tmp_path / "distill")
    monkeypatch.setenv("SELFREVISION_TEST_JUDGE_KEY", "sk-test")
    with FakeOpenAIServer(responder=judge_reply) as server:
        args = [f"config={PAPER / 'evaluate.yaml'}", f"datasets.0.input={run}",
                f"output_dir={tmp_path / 'out'}", "run_name=e", "wandb.mode=disabled",
                f"judge.model.openai.base_url={server.base_url}",
                "judge.model.openai.api_key_env=SELFREVISION_TEST_JUDGE_KEY"]
        assert run_job("evaluate", EvaluateConfig, run_evaluation, args) == 0
    # e0-e2, e5, e6 judged in one order each; e3's plans are identical (a tie, no call); e4 failed
    assert len(server.requests) == 5
    for request in server.requests:
        body = request.json
        assert "temperature" not in body  # the API's default, as published
        [message] = body["messages"]
        assert [p["type"] for p in message["content"]] == ["text", "image_url"]  # text, then the image
        assert message["content"][0]["text"].startswith(EXPECTED["judge_pairwise@authors-v1"][:200])
    [comparison] = json.loads((tmp_path / "out" / "e" / "results.json").read_text())["comparisons"]
    criteria = comparison["criteria"]
    assert (comparison["n"], comparison["identical"], comparison["missing"]) == (6, 1, 1)
    # "Plan A", "a" and "Tie" are ties when read as published; the chatty reply (cup 1) is
    # unparsed and stays in the denominator as nobody's win
    for criterion in ("Coverage", "Completeness", "Image-Grounded"):
        assert criteria[criterion]["tie"] == 100 and criteria[criterion]["unparsed"] == 1
    overall = criteria["Overall"]
    assert overall["target_win"] + overall["baseline_win"] == pytest.approx(100 * 4 / 6)


def noisy_image(path: Path, seed: int) -> None:
    pixels = np.random.default_rng(seed).integers(0, 255, (160, 200, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)


def prepare_reply(request: RecordedRequest) -> str:
    if request.texts()[0].startswith(EXPECTED["image_filter@authors-v1"][:40]):
        return '{"blurry": "ok", "darkness": "ok", "zoomed-in": "ok", "far-out": "ok", "decision": "keep"}'
    return json.dumps({k: v for i in (1, 2, 3) for k, v in (
        (f"User_Input{i}", f"Request {i}"), (f"Steps{i}", "Go | Do"), (f"Robot_Response{i}", "OK"))})


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_prepare_preset_filters_with_the_published_prompt(ray_local, tmp_path, monkeypatch):
    images = tmp_path / "images" / "kitchen"
    images.mkdir(parents=True)
    for i in range(3):
        noisy_image(images / f"k{i}.png", i)
    monkeypatch.setenv("SELFREVISION_TEST_KEY", "sk-test")
    with FakeOpenAIServer(responder=prepare_reply) as server:
        args = [f"config={PAPER / 'prepare.yaml'}", f"input={tmp_path / 'images'}", "limit=2",
                f"output_dir={tmp_path / 'out'}", "run_name=p", "wandb.mode=disabled",
                f"models.0.openai.base_url={server.base_url}", "models.0.openai.api_key_env=SELFREVISION_TEST_KEY"]
        assert run_job("prepare", PrepareConfig, run_prepare, args) == 0
    filters = [r for r in server.requests if r.texts()[0].startswith(EXPECTED["image_filter@authors-v1"][:40])]
    assert len(filters) == 2
    for request in filters:
        assert request.texts()[0] == EXPECTED["image_filter@authors-v1"]
    summary = json.loads((tmp_path / "out" / "p" / "summary.json").read_text())
    assert summary["status"] == "ok"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_blocks_preset_runs_with_the_tiny_planner(ray_local, tmp_path):
    first = preset("blocks").embodied.scenes[0].model_dump()
    args = [f"config={PAPER / 'blocks.yaml'}", f"output_dir={tmp_path}", "run_name=b", "wandb.mode=disabled",
            "embodied.planner={name: tiny, path: 'tiny:qwen2_5_vl', engine: transformers, num_cpus: 0.5}",
            "embodied.goals=[x]", f"embodied.scenes=[{json.dumps(first)}]", "embodied.loop.max_tokens=8",
            "embodied.loop.verify.max_tokens=4", "embodied.loop.max_rounds=1",
            "embodied.world.camera.width=160", "embodied.world.camera.height=120",
            "embodied.parallel.num_cpus_per_task=0.25", "ray.task_num_cpus=0.1"]
    assert run_job("evaluate", EvaluateConfig, run_evaluation, args) == 0
    summary = json.loads((tmp_path / "b" / "embodied.json").read_text())
    assert summary["cases"] == 1 and set(summary["success_rate"]) == {"p0", "crv_reference"}
