"""The runners: the asynchronous runner's admission, independence of examples and equivalence with
the lock-step reference style; the lock-step runner's batch composition, streaming admission,
isolation of failures, and equivalence with one-by-one execution (scripted, then with a real tiny
Qwen2.5-VL)."""

from __future__ import annotations

import asyncio
import itertools
import random
import time

import pytest
from PIL import Image

from benchmarks.reference_runners import run_examples_lockstep, run_examples_one_by_one
from selfrevision.config import ModelConfig
from selfrevision.distill import (
    DistillStats,
    ExampleScheduler,
    LoopConfig,
    LoopExample,
    run_examples,
    run_examples_async,
)
from selfrevision.engines import DelegatingEngine, Engine, EngineError, build_engine
from tests.fakes.scripted_engine import DelayedScriptedEngine, ScriptedCall, ScriptedEngine, prompt_name

WINS_AT = {"A": 1, "B": 3, "C": 2, "D": 1, "E": 4, "F": 1}  # attempt whose revision wins, per request


def request_of(call: ScriptedCall) -> str:
    return call.prompt.split('User Input: "', 1)[1][0]


def make_engine(*, delay=None, **overrides) -> ScriptedEngine:
    """crv replies that depend on the example: request X's plans are tagged X, and its
    verifier says yes at attempt WINS_AT[X]. With ``delay`` its awaited calls take that long."""
    counters: dict[str, itertools.count] = {}

    def revise(call):
        r = request_of(call)
        return f"<plan>1. {r} rev{next(counters.setdefault(r, itertools.count(1)))}</plan>"

    def verify(call):
        r = request_of(call)
        return "yes" if call.prompt.split('Plan 2: "1. ', 1)[1].startswith(f"{r} rev{WINS_AT[r]}") else "no"

    replies = {
        "initial_plan": lambda c: f"<plan>1. {request_of(c)} p0</plan>",
        "critique": "<critic>1. vague</critic>",
        "revise": revise,
        "verify": verify,
    }
    replies.update(overrides)
    return ScriptedEngine(replies) if delay is None else DelayedScriptedEngine(replies, delay=delay)


def examples(requests="ABCDEF"):
    return [LoopExample(f"id-{r}", Image.new("RGB", (32, 32), (10 * i, 0, 0)), f"{r} task")
            for i, r in enumerate(requests)]


def by_id(results):
    return {r.example_id: r for r in results}


def read_as_needed(requests, pulled: list[tuple[str, float]]):
    """``examples(requests)`` as a stream that notes in ``pulled`` each ``(example_id, time)`` read."""
    for ex in examples(requests):
        pulled.append((ex.example_id, time.perf_counter()))
        yield ex


def same_outcome(a, b):
    assert (a.final_plan, a.p0, a.improved, a.rounds, a.error) == (b.final_plan, b.p0, b.improved, b.rounds, b.error)
    assert [(s.stage, s.output, s.seed, s.verdict, s.flag) for s in a.trace] == \
        [(s.stage, s.output, s.seed, s.verdict, s.flag) for s in b.trace]


# --- the asynchronous runner --------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_async_results_equal_the_lockstep_runner_whatever_the_timing():
    jitter = random.Random(7)
    delayed = make_engine(delay=lambda call: jitter.uniform(0, 0.01))
    cfg = LoopConfig(strategy="crv", temperature=0.7, max_active=3)
    results = list(run_examples(delayed, examples(), cfg))
    reference = by_id(run_examples_lockstep(make_engine(), examples(), cfg))
    assert sorted(r.example_id for r in results) == sorted(reference)
    for r in results:
        same_outcome(r, reference[r.example_id])
    assert all(len(b) == 1 for b in delayed.batches)  # one awaited request per call: no barrier
    assert delayed.max_examples_in_flight == 3


@pytest.mark.timeout(60)
def test_a_finished_example_frees_its_slot_while_the_others_still_wait():
    pulled: list[tuple[str, float]] = []
    # B's calls are slow; A, C and D answer at once: C and D run through the slot A frees, while B waits.
    engine = make_engine(delay=lambda call: 0.15 if request_of(call) == "B" else 0.001)
    results = list(run_examples(engine, read_as_needed("ABCD", pulled), LoopConfig(max_active=2)))
    # In lock step B (10 calls) would finish before C (7 calls, admitted after A's 4): A B C D.
    assert [r.example_id for r in results] == ["id-A", "id-C", "id-D", "id-B"]
    assert engine.max_examples_in_flight == 2  # the admission bound, never exceeded
    b_calls = [(start, end) for call, start, end in engine.spans if request_of(call) == "B"]
    assert dict(pulled)["id-D"] < b_calls[1][0]  # D came in (and left) during B's first call
    assert [e for e, _ in pulled] == ["id-A", "id-B", "id-C", "id-D"]
    b = by_id(results)["id-B"]
    assert b.engine_time_s == pytest.approx(sum(end - start for start, end in b_calls), rel=0.2)
    assert b.n_calls * 0.15 <= b.engine_time_s <= b.wall_time_s


@pytest.mark.timeout(60)
def test_async_runner_reads_no_example_ahead_of_a_free_slot():
    pulled: list[tuple[str, float]] = []
    engine = make_engine(delay=lambda call: 0.0)
    stream = run_examples(engine, read_as_needed("ABCDEF", pulled), LoopConfig(max_active=2))
    first = next(stream)
    assert first.example_id == "id-A" and [e for e, _ in pulled] == ["id-A", "id-B"]
    rest = list(stream)
    assert sorted(r.example_id for r in [first, *rest]) == [f"id-{r}" for r in "ABCDEF"]


@pytest.mark.timeout(60)
def test_async_engine_error_ends_only_its_example_and_a_raising_engine_fails_the_run():
    engine = make_engine(delay=lambda call: 0.001)
    crit = engine.replies["critique"]
    engine.replies["critique"] = lambda c: ScriptedEngine.error("boom") if request_of(c) == "B" else crit
    results = by_id(run_examples(engine, examples("ABC"), LoopConfig()))
    assert results["id-B"].error == "engine error at critique (call 1): boom"
    assert results["id-A"].final_plan == "1. A rev1" and results["id-C"].final_plan == "1. C rev2"

    def broken(call):
        raise EngineError("the server is gone")

    with pytest.raises(EngineError, match="the server is gone"):
        list(run_examples(make_engine(delay=lambda call: 0.0, critique=broken), examples("ABC"), LoopConfig()))


@pytest.mark.timeout(60)
def test_one_scheduler_bounds_examples_across_concurrent_batches():
    engine = make_engine(delay=lambda call: 0.002)
    scheduler = ExampleScheduler(engine, LoopConfig(), max_active=3)
    seen_active = []

    async def batch(items):
        results = await asyncio.gather(*(scheduler.run(ex) for ex in items))
        seen_active.append(scheduler.active)
        return results

    async def main():
        return await asyncio.gather(batch(examples("ABC")), batch(examples("DEF")))

    first, second = asyncio.run(main())
    assert [r.example_id for r in first + second] == [f"id-{r}" for r in "ABCDEF"]
    assert all(r.error is None for r in first + second)
    assert engine.max_examples_in_flight == 3 and scheduler.active == 0


@pytest.mark.timeout(60)
def test_async_iterator_accepts_async_input_and_the_sync_wrapper_refuses_a_running_loop():
    async def source():
        for ex in examples("AB"):
            yield ex

    async def main():
        found = [r.example_id async for r in run_examples_async(make_engine(), source(), LoopConfig())]
        with pytest.raises(RuntimeError, match="run_examples_async"):
            run_examples(make_engine(), examples("A"), LoopConfig())
        return found

    assert sorted(asyncio.run(main())) == ["id-A", "id-B"]
    assert list(run_examples(make_engine(), [], LoopConfig())) == []


# --- the lock-step reference style --------------------------------------------------------------


def test_each_engine_call_gets_the_pending_calls_of_all_active_examples():
    engine = make_engine()
    results = list(run_examples_lockstep(engine, examples("ABCD"), LoopConfig()))
    # A and D win at attempt 1 (4 calls), C at 2 (7), B at 3 (10): the batch shrinks as they leave.
    assert [len(b) for b in engine.batches] == [4, 4, 4, 4, 2, 2, 2, 1, 1, 1]
    assert all(len({c.prompt_name for c in b}) == 1 for b in engine.batches)  # examples move in lockstep
    assert [r.example_id for r in results] == ["id-A", "id-D", "id-C", "id-B"]  # in order of finishing
    assert {r.example_id: r.n_calls for r in results} == {"id-A": 4, "id-B": 10, "id-C": 7, "id-D": 4}
    assert {r.example_id: r.final_plan for r in results} == {
        "id-A": "1. A rev1", "id-B": "1. B rev3", "id-C": "1. C rev2", "id-D": "1. D rev1"}


def test_max_active_bounds_the_batch_and_new_examples_stream_in():
    pulled: list[tuple[str, float]] = []
    engine = make_engine()
    stream = run_examples_lockstep(engine, read_as_needed("ABCDEF", pulled), LoopConfig(max_active=2))
    first = next(stream)
    assert first.example_id == "id-A" and len(pulled) == 2  # nothing read ahead of need
    results = [first, *stream]
    assert len(pulled) == 6 and sorted(r.example_id for r in results) == [f"id-{r}" for r in "ABCDEF"]
    assert max(len(b) for b in engine.batches) == 2
    # As soon as A leaves, C joins B in the very next batch.
    assert {request_of(c) for c in engine.batches[4]} == {"B", "C"}
    assert engine.batches[4][1].prompt_name == "initial_plan"


def test_score_calls_are_batched_across_examples():
    engine = make_engine()
    engine.scores = lambda call: {"yes": 0.0, "no": -1.0}
    results = list(run_examples_lockstep(engine, examples("ABC"), LoopConfig(verify={"mode": "logprob"})))
    assert [(b[0].kind, len(b)) for b in engine.batches] == [("generate", 3)] * 3 + [("score", 3)]
    assert all(r.final_plan.endswith("rev1") for r in results)


def test_lockstep_an_engine_error_in_one_example_does_not_affect_the_others():
    engine = make_engine()
    crit = engine.replies["critique"]
    engine.replies["critique"] = lambda c: ScriptedEngine.error("boom") if request_of(c) == "B" else crit
    results = {r.example_id: r for r in run_examples_lockstep(engine, examples("ABC"), LoopConfig())}
    assert results["id-B"].error == "engine error at critique (call 1): boom"
    assert results["id-B"].final_plan is None
    assert results["id-A"].error is None and results["id-A"].final_plan == "1. A rev1"
    assert results["id-C"].error is None and results["id-C"].final_plan == "1. C rev2"
    summary = DistillStats.of_results(results.values()).as_dict()
    assert (summary["done"], summary["ok"], summary["errors"], summary["improved"]) == (3, 2, 1, 2)
    assert summary["error_reasons"] == {"engine error at critique": 1}
    assert summary["calls"] == 4 + 2 + 7 and summary["flags"] == {"engine_error": 1}
    assert summary["calls_per_example"] == (4 + 7) / 2  # ok examples only


def test_one_by_one_makes_one_request_per_engine_call_with_fresh_image_keys():
    batched_engine, single_engine = make_engine(), make_engine()
    batched = {r.example_id: r for r in run_examples_lockstep(batched_engine, examples("ABC"), LoopConfig())}
    single = list(run_examples_one_by_one(single_engine, examples("ABC"), LoopConfig()))
    assert all(len(b) == 1 for b in single_engine.batches)
    assert [r.example_id for r in single] == ["id-A", "id-B", "id-C"]
    assert [request_of(c) for c in single_engine.calls] == ["A"] * 4 + ["B"] * 10 + ["C"] * 7
    keys = [c.image_keys[0] for c in single_engine.calls]
    assert len(set(keys)) == len(keys)
    list(run_examples_one_by_one(single_engine, examples("ABC"), LoopConfig()))  # a second run, same engine
    again = [c.image_keys[0] for c in single_engine.calls[len(keys):]]
    assert again and not set(again) & set(keys)
    assert len({c.image_keys[0] for c in batched_engine.calls if request_of(c) == "A"}) == 1
    for r in single:
        assert r.final_plan == batched[r.example_id].final_plan
        assert r.stages == batched[r.example_id].stages
        assert [s.seed for s in r.trace] == [s.seed for s in batched[r.example_id].trace]


class SlowEngine(ScriptedEngine):
    """A :class:`ScriptedEngine` whose every ``generate`` takes at least 50 ms."""

    def generate(self, requests):
        time.sleep(0.05)
        return super().generate(requests)


def test_lockstep_runner_accepts_a_finite_list_and_an_empty_input():
    assert list(run_examples_lockstep(make_engine(), [], LoopConfig())) == []
    engine = SlowEngine(make_engine().replies)
    (result,) = run_examples_lockstep(engine, examples("A"), LoopConfig(strategy="p0"))
    assert result.final_plan == "1. A p0" and len(engine.calls) == 1
    # Its one engine call is timed (at least the 50 ms it slept) and within the example's wall time.
    assert 0.05 <= result.engine_time_s <= result.wall_time_s


# --- the real thing: a tiny random-weight Qwen2.5-VL through the transformers engine -------------


class Parseable(DelegatingEngine):
    """Delegates every call to a real engine, then wraps its (degenerate: random weights emit
    newlines) text in the tags the loop reads, adding the real prompt length so plans differ
    per example and stage. Batching, padding, images and the verify decisions (logprob mode)
    all stay the real engine's."""

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.raw: list[str] = []

    def _wrap(self, request, g):
        self.raw.append(g.text)
        critique = prompt_name(request.messages[-1]["content"][-1]["text"]) == "critique"
        tag = "critic" if critique else "plan"
        g.text = f"<{tag}>1. step {g.prompt_tokens}{g.text}</{tag}>"
        return g

    def generate(self, requests):
        return [self._wrap(r, g) for r, g in zip(requests, self.engine.generate(requests), strict=True)]

    async def generate_async(self, request):
        return self._wrap(request, await self.engine.generate_async(request))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_async_loop_matches_one_by_one_on_a_real_tiny_qwen(tiny_qwen_path):
    cfg = LoopConfig(temperature=0.0, max_tokens=16, revisions_per_round=2, max_rounds=1,
                     verify={"mode": "logprob"})
    items = [LoopExample(f"ex{i}", Image.new("RGB", (56 + 28 * i, 56), color), request)
             for i, (color, request) in enumerate([((200, 40, 40), "Wipe the table"),
                                                   ((40, 200, 40), "Water the plant in the corner"),
                                                   ((40, 40, 200), "Stack the cups")])]
    with build_engine(ModelConfig(path=tiny_qwen_path, engine="transformers", batch_size=8)) as real:
        batched_engine, single_engine = Parseable(real), Parseable(real)
        batched = {r.example_id: r for r in run_examples(batched_engine, items, cfg)}
        single = list(run_examples_one_by_one(single_engine, items, cfg))
    assert single_engine.raw and sorted(single_engine.raw) == sorted(batched_engine.raw)
    for r in single:
        b = batched[r.example_id]
        assert r.error is None and b.error is None
        assert r.stages == b.stages and r.stages[:4] == ["initial_plan", "critique", "revise", "verify"]
        assert r.p0 == b.p0 and r.final_plan == b.final_plan
        assert [s.output for s in r.trace] == [s.output for s in b.trace]
        assert [s.margin for s in r.trace] == pytest.approx([s.margin for s in b.trace], abs=1e-3)
        assert r.completion_tokens == b.completion_tokens > 0


def _union_s(spans) -> float:
    """How long at least one of the ``(call, start, end)`` spans was open."""
    total, reach = 0.0, float("-inf")
    for _, start, end in sorted(spans, key=lambda s: s[1]):
        total += max(0.0, end - max(start, reach))
        reach = max(reach, end)
    return total


@pytest.mark.parametrize("max_active", [1, 3])
def test_the_examples_shares_of_engine_busy_time_add_up_to_the_time_a_call_was_in_flight(max_active):
    """engine_busy_s splits each moment between the examples awaiting then: summed, the engine's busy
    time (the union of its calls' spans), which overlapping engine_time_s overstates ~max_active-fold."""
    engine = make_engine(delay=lambda call: 0.01)
    results = list(run_examples(engine, examples(), LoopConfig(strategy="crv", max_rounds=2), max_active=max_active))
    busy, union = sum(r.engine_busy_s for r in results), _union_s(engine.spans)
    assert busy == pytest.approx(union, rel=0.1)
    assert all(0 < r.engine_busy_s <= r.engine_time_s + 1e-9 for r in results)
    overlap = sum(r.engine_time_s for r in results) / busy
    assert overlap == pytest.approx(1.0, abs=0.05) if max_active == 1 else overlap > 2.0
