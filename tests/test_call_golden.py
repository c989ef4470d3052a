"""The model calls stay byte-identical across refactors: a sampled ``crv`` run's trace JSON and an
asker's requests, compared with a golden recorded before issue 26 moved both onto one call core.

The scripted engine's reply is a digest of everything a call sends (roles, part order, image keys,
texts, sampling and seed) and of how often that exact request was seen before, so a change to a
prompt, the message layout, a seed or a token count changes the replies, the trace and the golden.
Regenerate (only for an intended change, and say why in the commit): ``python -m tests.test_call_golden``.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

from PIL import Image

from selfrevision.distill import LoopConfig, LoopExample, run_examples
from selfrevision.engines import SamplingParams
from selfrevision.engines.asker import Asker, Query, known_values
from tests.fakes.scripted_engine import DelayedScriptedEngine, ScriptedCall
from tests.test_engines_asker import fields

GOLDEN = Path(__file__).parent / "fixtures" / "golden_calls.json"
WORDS = ["wipe", "lift", "place", "turn", "open", "close", "push", "grasp", "scan", "stack", "rinse", "fold"]
CONFIG = {"strategy": "crv", "temperature": 0.7, "temperature_increment": 0.1, "revisions_per_round": 2,
          "max_rounds": 2, "p0_retries": 1, "seed": 11, "system_prompt": "system@authors-v1"}


def layout(call: ScriptedCall) -> list[dict]:
    """What a call sends, with each image as its key and each text as its digest and length."""
    def part(p):
        if p["type"] == "image":
            return {"type": "image", "key": p["key"], "data": p.get("data") is not None}
        return {"type": "text", "sha": hashlib.sha1(p["text"].encode()).hexdigest()[:12], "chars": len(p["text"])}

    return [{"role": m["role"], "content": m["content"] if isinstance(m["content"], str)
             else [part(p) for p in m["content"]]} for m in call.messages]


def request_digest(call: ScriptedCall, seen: Counter) -> int:
    s = call.sampling
    sent = json.dumps([layout(call), s.temperature, s.top_p, s.max_tokens, s.seed])
    seen[sent] += 1
    return int.from_bytes(hashlib.blake2b(f"{sent}#{seen[sent]}".encode(), digest_size=8).digest(), "big")


def loop_engine() -> DelayedScriptedEngine:
    """Replies of every kind a crv loop reads, each picked by the call's digest: plans that parse or
    not, empty critiques, verdicts either way; the delays reorder the examples' calls."""
    seen: Counter = Counter()

    def reply(call: ScriptedCall) -> str:
        h = request_digest(call, seen)
        words = " ".join(WORDS[(h >> (4 * i)) % len(WORDS)] for i in range(1 + h % 4))
        if call.prompt_name == "critique":
            return "" if h % 5 == 0 else f"<critic>1. {words} is vague</critic>"
        if call.prompt_name == "verify":
            return "Yes" if h % 3 == 0 else "No, plan 1 is better"
        if h % 4 == 0:
            return f"I would {words}."  # no plan structure
        return f"<plan>1. {words}\n2. {WORDS[h % len(WORDS)]} again</plan>"

    return DelayedScriptedEngine(reply, delay=lambda call: (hash(call.prompt) % 3) / 1000)


def loop_examples() -> list[LoopExample]:
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (90, 90, 90), (250, 250, 0)]
    requests = ["Wipe the table", "Put the cup in the sink", "Stack the red block on the blue one",
                "Open the drawer and take out the spoon", "Water the plant"]
    examples = [LoopExample(f"ex{i}", Image.new("RGB", (32, 24), colour), request)
                for i, (colour, request) in enumerate(zip(colours, requests, strict=True))]
    return [*examples, LoopExample("text-only", None, "Turn off the lights")]


def loop_golden() -> dict:
    results = sorted(run_examples(loop_engine(), loop_examples(), LoopConfig(**CONFIG)), key=lambda r: r.example_id)
    timing = {"wall_time_s", "engine_time_s", "engine_busy_s"}
    return {r.example_id: {k: v for k, v in r.to_row().items() if k not in timing} for r in results}


def asker_golden() -> dict:
    """What an asker sends and keeps: image first and last, stored bytes, a system turn, greedy
    first attempts and seeded retries, the most complete reply kept."""
    seen: Counter = Counter()

    def reply(call: ScriptedCall) -> str:
        h = request_digest(call, seen)
        return ['{"a": 1}', "no json", '{"a": 2, "b": 3}'][h % 3]

    images = {f"img-{i}": Image.new("RGB", (8, 8), (40 * i, 10, 10)) for i in range(3)}
    queries = [Query(f"k{i}", f"question {i}", f"img-{i % 3}", system_prompt="be brief" if i % 2 else None)
               for i in range(6)] + [Query("held", "held image", image=images["img-1"], image_data=b"png")]
    out = {}
    for image_last in (False, True):
        engine = DelayedScriptedEngine(reply)
        asker = Asker(engine, SamplingParams(0.0, 0.9, 64), retries=2, retry_temperature=0.8, seed=5,
                      rank=known_values, load_image=images.__getitem__, image_last=image_last,
                      load_image_data=lambda image_id: image_id.encode(), concurrency=2)
        answers = asker.ask(queries, fields)
        out["last" if image_last else "first"] = {
            "calls": [{"layout": layout(c), "temperature": c.sampling.temperature, "top_p": c.sampling.top_p,
                       "max_tokens": c.sampling.max_tokens, "seed": c.sampling.seed}
                      for c in sorted(engine.calls, key=lambda c: (c.prompt, c.sampling.temperature or 0))],
            "answers": {k: [a.value, a.ok, a.attempts, a.reply, a.prompt_tokens, a.completion_tokens]
                        for k, a in sorted(answers.items())},
        }
    return out


def golden() -> dict:
    return {"crv": loop_golden(), "asker": asker_golden()}


def test_a_sampled_crv_run_and_an_askers_calls_match_the_golden():
    expected = json.loads(GOLDEN.read_text())
    actual = json.loads(json.dumps(golden()))
    for example_id, row in expected["crv"].items():
        assert actual["crv"][example_id]["trace"] == row["trace"], example_id  # the trace JSON, byte for byte
    assert actual == expected


def test_the_golden_run_covers_what_it_pins():
    """The golden is only worth its bytes if the run took every path it claims to pin."""
    expected = json.loads(GOLDEN.read_text())
    steps = [s for row in expected["crv"].values() for s in json.loads(row["trace"])]
    assert {s["flag"] for s in steps} >= {None, "raw_fallback", "empty_critique", "unparsed_revision"}
    assert {s["attempt"] for s in steps if s["stage"] == "initial_plan"} == {1, 2}  # p0 retried
    assert any(s["seed"] is not None for s in steps) and any(s["seed"] is None for s in steps)
    assert any(row["improved"] for row in expected["crv"].values())
    assert any(not row["improved"] for row in expected["crv"].values())
    attempts = [a[2] for a in expected["asker"]["first"]["answers"].values()]
    assert max(attempts) > 1 and min(attempts) == 1


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(golden(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
