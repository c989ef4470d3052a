"""A budget that stops cleanly (``selfrevision.budget``): the admission rule, each job's admission point
(distill's scheduler, prepare's model stage, the judge's asker), the job contract's status and exit
code, and the distill job end to end against a local server (stop, then resume exactly once)."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest
from PIL import Image

from selfrevision.budget import BUDGET_EXHAUSTED, Budget, usage
from selfrevision.config.schema import ModelConfig, Pricing
from selfrevision.distill import ExampleScheduler, LoopConfig, LoopExample
from selfrevision.engines import SamplingParams
from selfrevision.engines.asker import Asker, Query
from selfrevision.prompts import ParseResult
from selfrevision.runtime import BUDGET_EXHAUSTED_EXIT, RunContext, run_job
from tests.fakes.scripted_engine import DelayedScriptedEngine
from tests.test_distill_replicas import reply as four_calls  # every call parses, verify says yes: 4 calls

PRICE = Pricing(input_per_mtok=1.0, output_per_mtok=1.0)  # a dollar per million tokens, read or written


def spend(budget: Budget, costs: list[float], concurrency: int) -> list[bool]:
    """Admit up to ``concurrency`` inputs at once, each settling its cost after a short wait."""
    admitted: list[bool] = []

    async def one(cost: float) -> None:
        ok = await budget.admit()
        admitted.append(ok)
        if ok:
            await asyncio.sleep(0.001)
            await budget.settle(usage(1, 0, 0, cost))

    async def main() -> None:
        lanes = asyncio.Semaphore(concurrency)

        async def lane(cost: float) -> None:
            async with lanes:
                await one(cost)

        await asyncio.gather(*(lane(c) for c in costs))

    asyncio.run(main())
    return admitted


def test_admission_reserves_the_expected_cost_of_every_input_in_flight_and_stops_for_good():
    budget = Budget(max_cost_usd=1.0)
    admitted = spend(budget, [0.1] * 30, concurrency=8)
    assert budget.exhausted and budget.in_flight == 0
    assert 1.0 - 0.1 <= budget.spent <= 1.0 + 1e-9  # within one input's cost, never past the cap
    first_refusal = admitted.index(False)
    assert not any(admitted[first_refusal:])  # no input admitted after the first refusal
    state = budget.snapshot()
    assert state["exhausted"] and state["admitted"] == sum(admitted) and state["refused"] == admitted.count(False)


def test_before_any_input_has_settled_one_is_admitted_at_a_time():
    budget = Budget(max_cost_usd=0.05)
    admitted = spend(budget, [0.2] * 5, concurrency=5)
    assert admitted.count(True) == 1 and budget.spent == pytest.approx(0.2)  # the first input alone went


def test_without_a_cap_every_input_is_admitted_and_a_recording_budget_keeps_each_usage():
    budget = Budget(record=True)
    assert all(spend(budget, [0.1, 0.2, None], concurrency=3))
    asyncio.run(budget.charge(usage(2, 10, 5, 0.5)))
    assert budget.spent == pytest.approx(0.8) and not budget.exhausted
    assert sorted(item["calls"] for item in budget.snapshot()["items"]) == [1, 1, 1, 2]


def loop_examples(n: int) -> list[LoopExample]:
    return [LoopExample(f"id-{i}", Image.new("RGB", (16, 16), (i, 0, 0)), f"task {i}") for i in range(n)]


def test_the_distill_scheduler_runs_no_example_the_budget_refuses():
    engine = DelayedScriptedEngine({"initial_plan": "<plan>1. Go to the cup.</plan>",
                                    "critique": "<critic>vague</critic>", "revise": "<plan>1. Go.</plan>",
                                    "verify": "yes"}, delay=lambda call: 0.001)
    cfg = LoopConfig(strategy="crv", max_active=4)
    probe = ExampleScheduler(engine, cfg)
    one = asyncio.run(probe.run(loop_examples(1)[0]))
    per_example = (one.prompt_tokens + one.completion_tokens) / 1e6
    budget = Budget(max_cost_usd=5.5 * per_example)
    scheduler = ExampleScheduler(engine, cfg, budget=budget, pricing=PRICE)

    async def main():
        return await asyncio.gather(*(scheduler.run(ex) for ex in loop_examples(12)))

    results = asyncio.run(main())
    ran = [r for r in results if r is not None]
    assert 4 <= len(ran) <= 6 and budget.exhausted
    assert abs(budget.spent - 5.5 * per_example) <= per_example * 1.01
    assert budget.spent == pytest.approx(sum(r.prompt_tokens + r.completion_tokens for r in ran) / 1e6)


def test_the_asker_answers_a_refused_query_with_the_budget_error_and_caches_none_of_them():
    class Cache(dict):
        def get(self, key):
            return super().get(key)

        def put_many(self, records):
            self.update({r["key"]: r for r in records})

    engine = DelayedScriptedEngine(lambda call: "fine words here", delay=lambda call: 0.001)
    cache = Cache()
    asker = Asker(engine, SamplingParams(max_tokens=8), cache=cache, concurrency=4)
    asker.pricing, asker.budget = PRICE, Budget(max_cost_usd=1e-9)  # the first query spends it all
    answers = asker.ask([Query(f"q{i}", f"question {i}") for i in range(6)], lambda t: ParseResult(t, True, "raw"))
    refused = [a for a in answers.values() if a.error == BUDGET_EXHAUSTED]
    assert len(refused) == 5 and asker.calls == 1 and set(cache) == {"q0"}


def test_the_first_prepare_model_stage_leaves_a_refused_image_pending_and_a_later_stage_passes_it_by(monkeypatch):
    import pipelines.prepare_model_stage as stage_module
    from selfrevision.prepare.config import FilterConfig, GoalsConfig

    context = type("Context", (), {"get_node_id": lambda self: "node"})
    monkeypatch.setattr(stage_module.ray, "get_runtime_context", context)
    engine = DelayedScriptedEngine(lambda call: "1. Go to the sink.", delay=lambda call: 0.0)
    model = ModelConfig(path="gpt-4o", engine="openai", pricing=PRICE).model_dump()
    budget = Budget(max_cost_usd=1e-9)
    stage = stage_module.ModelStage(model, ["goals"], FilterConfig().model_dump(), GoalsConfig().model_dump(), 0,
                                    engine_factory=lambda m: engine, budget=budget, admits=True)
    calls, answers = [], []

    async def process(row, sync=False):  # one call through the stage's own asker, priced at the model's price
        calls.append(row["image_id"])
        answers.append(await stage.askers["goals"].answer(Query(row["image_id"], "Name three goals."),
                                                          lambda t: ParseResult(t, True, "raw"), sync))
        return answers[-1:]

    monkeypatch.setattr(stage, "process", process)
    rows = [{"image_id": f"i{i}", "status": "pending", "reasons": []} for i in range(3)]

    async def main():
        for row in rows:
            await stage.spend(row)

    asyncio.run(main())
    assert calls == ["i0"] and [r["reasons"] for r in rows[1:]] == [[BUDGET_EXHAUSTED]] * 2
    [answer] = answers
    assert answer.prompt_tokens > 0 and budget.spent == pytest.approx(
        (answer.prompt_tokens + answer.completion_tokens) / 1e6)  # PRICE: a dollar per million tokens
    later = stage_module.ModelStage(model, ["goals"], FilterConfig().model_dump(), GoalsConfig().model_dump(), 0,
                                    engine_factory=lambda m: engine, budget=budget, admits=False)
    seen = []
    monkeypatch.setattr(later, "spend", lambda row: asyncio.sleep(0, seen.append(row["image_id"])))
    monkeypatch.setattr(stage_module, "to_table", lambda rows: rows)
    asyncio.run(later(type("T", (), {"to_pylist": lambda s: rows})()))
    assert seen == ["i0"]  # the refused images are not asked by the next stage either


def test_the_prepare_driver_writes_no_image_the_budget_left_pending():
    from pipelines.prepare_job import stream_outputs
    from pipelines.prepare_stats import RunStats
    from selfrevision.prepare.config import PrepareConfig
    from selfrevision.prepare.records import FILTERED, decide, new_row, to_table

    rows = [new_row({"image_id": f"i{i}", "image_path": f"{i}.jpg", "category": "kitchen"}, "node") for i in range(4)]
    decide(rows[0], FILTERED, "filter", ["decision=filter"])
    rows[1]["reasons"] = [BUDGET_EXHAUSTED]  # refused: still pending

    class Dataset:
        def iter_batches(self, **kwargs):
            yield to_table(rows[:2])

    class Writer:
        written: list = []

        def add(self, batch):
            self.written.extend(batch)

        def close(self):
            pass

    writer, stats = Writer(), RunStats()
    tracker = type("Tracker", (), {"log": lambda self, metrics: None})()
    stream_outputs(PrepareConfig(progress=False), Dataset(), 2, writer, stats, tracker)
    assert [r["image_id"] for r in writer.written] == ["i0"] and stats.processed == 1


def run_demo_job(tmp_path: Path, monkeypatch, main) -> tuple[int, dict]:
    from selfrevision.distill.config import DistillConfig

    monkeypatch.setattr(sys, "argv", ["distill", f"output_dir={tmp_path}", "run_name=r", "wandb.mode=disabled"])
    monkeypatch.setattr("selfrevision.runtime.preflight", lambda cfg: None)
    monkeypatch.setattr("selfrevision.runtime.check_local_resources", lambda cfg: None)
    monkeypatch.setattr("selfrevision.runtime.write_run_report", lambda job, location: None)
    code = run_job("distill", DistillConfig, main)
    return code, json.loads((tmp_path / "r" / "summary.json").read_text())


def test_an_exhausted_budget_is_the_jobs_own_status_and_exit_code(tmp_path, monkeypatch, capsys):
    def main(cfg, ctx: RunContext) -> dict:
        return {"cost_usd": 1.02, "budget": {"max_cost_usd": 1.0, "spent_usd": 1.02, "exhausted": True}}

    code, summary = run_demo_job(tmp_path, monkeypatch, main)
    assert code == BUDGET_EXHAUSTED_EXIT == 3 and summary["status"] == "budget_exhausted"
    message = [line for line in capsys.readouterr().err.splitlines() if "budget" in line]
    assert message == ["distill: budget of $1.0 spent ($1.02); rerun with a larger budget.max_cost_usd to go on"]

    code, summary = run_demo_job(tmp_path, monkeypatch, lambda cfg, ctx: {"budget": {"exhausted": False}})
    assert code == 0 and summary["status"] == "ok"


EXAMPLES = 12


def distill_within(tmp_path: Path, server, max_cost_usd: float) -> tuple[int, dict]:
    from pipelines.distill_job import run_distill
    from selfrevision.distill.config import DistillConfig

    args = [f"output_dir={tmp_path}", "run_name=capped", f"input={tmp_path / 'pairs'}", "wandb.mode=disabled",
            "ray.task_num_cpus=0.1", "examples_per_batch=2", "loop.strategy=crv", "loop.max_active=4",
            "models=[{name: teacher, engine: openai, path: gpt-4o, num_cpus: 0.25, max_concurrent_batches: 2}]",
            f"models.0.openai.base_url={server.base_url}", f"budget.max_cost_usd={max_cost_usd}"]
    code = run_job("distill", DistillConfig, run_distill, args)
    return code, json.loads((tmp_path / "capped" / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_distill_stops_at_its_budget_and_a_larger_budget_finishes_every_example_once(ray_local, tmp_path):
    from selfrevision.cost import KNOWN_PRICES, cost_usd
    from selfrevision.io import read_shards
    from tests.fakes.openai_server import FakeOpenAIServer
    from tests.support.pairs import write_pairs

    write_pairs(tmp_path / "pairs", EXAMPLES)
    shards = str(tmp_path / "capped" / "teacher" / "shards")
    cap = 0.008  # about four examples at gpt-4o's price and the fake's word-count usage
    with FakeOpenAIServer(four_calls) as server:
        code, summary = distill_within(tmp_path, server, cap)
    first = read_shards(shards).to_pylist()
    assert code == BUDGET_EXHAUSTED_EXIT and summary["status"] == "budget_exhausted"
    assert 0 < len(first) < EXAMPLES and len(server.requests) == 4 * len(first)  # nothing refused was asked
    per_example = [cost_usd(KNOWN_PRICES["gpt-4o"], r["prompt_tokens"], r["completion_tokens"]) for r in first]
    assert abs(summary["cost_usd"] - cap) <= max(per_example)
    assert summary["budget"]["exhausted"] and summary["budget"]["spent_usd"] == pytest.approx(summary["cost_usd"])

    with FakeOpenAIServer(four_calls) as again:
        code, summary = distill_within(tmp_path, again, 1.0)
    rows = read_shards(shards).to_pylist()
    assert code == 0 and summary["status"] == "ok"
    assert len(rows) == EXAMPLES and len({r["example_id"] for r in rows}) == EXAMPLES
    assert all(r["error"] is None for r in rows) and len(again.requests) == 4 * (EXAMPLES - len(first))
    assert summary["models"]["teacher"]["processed_this_run"] == EXAMPLES - len(first)


def prepare_within(tmp_path: Path, server, *overrides: str) -> tuple[int, dict | None]:
    from pipelines.prepare_job import run_prepare
    from selfrevision.prepare.config import PrepareConfig

    args = [f"output_dir={tmp_path}", "run_name=capped", f"input={tmp_path / 'images'}", "wandb.mode=disabled",
            "progress=false", f"models.0.openai.base_url={server.base_url}", "ray.task_num_cpus=0.1", *overrides]
    code = run_job("prepare", PrepareConfig, run_prepare, args)
    summary = tmp_path / "capped" / "summary.json"
    return code, json.loads(summary.read_text()) if summary.exists() else None


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_prepare_estimates_then_stops_at_its_budget_and_a_rerun_decides_every_image_once(ray_local, tmp_path):
    from selfrevision.cost import KNOWN_PRICES, cost_usd
    from selfrevision.io import read_shards
    from tests.fakes.openai_server import FakeOpenAIServer
    from tests.fixtures import prepare_data as data
    from tests.fixtures.prepare_replies import PaperFormatServer

    for i in range(10):  # widths the scripted server keeps, each with its goals
        (tmp_path / "images" / "kitchen").mkdir(parents=True, exist_ok=True)
        (tmp_path / "images" / "kitchen" / f"{i}.jpg").write_bytes(data.encode(data.scene(342 + i, 240, seed=i)))
    with FakeOpenAIServer(responder=PaperFormatServer()) as server:
        assert prepare_within(tmp_path, server, "estimate=true", "estimate.sample=2") == (0, None)
        assert len(server.requests) == 2 * 2  # two sampled images, a filter and a goals call each
    estimate = json.loads((tmp_path / "capped" / "estimate.json").read_text())
    assert estimate["unit"] == "images" and estimate["inputs"] == 10 and estimate["calls"]["projected"] == 20
    cap = 3.5 * estimate["cost_usd"]["projected"] / 10

    with FakeOpenAIServer(responder=PaperFormatServer()) as server:
        code, summary = prepare_within(tmp_path, server, f"budget.max_cost_usd={cap}")
    decided = read_shards(str(tmp_path / "capped" / "decisions")).to_pylist()
    assert code == BUDGET_EXHAUSTED_EXIT and summary["status"] == "budget_exhausted"
    assert 0 < len(decided) < 10 and all(r["status"] == "kept" for r in decided)
    price = KNOWN_PRICES["gpt-4o"]
    per_image = [cost_usd(price, r["filter_prompt_tokens"] + r["goal_prompt_tokens"],
                          r["filter_completion_tokens"] + r["goal_completion_tokens"]) for r in decided]
    assert abs(summary["cost_usd"] - cap) <= max(per_image)

    with FakeOpenAIServer(responder=PaperFormatServer()) as again:
        code, summary = prepare_within(tmp_path, again, "budget.max_cost_usd=10")
        assert len(again.requests) == 2 * (10 - len(decided))  # the decided images are not asked again
    decisions = read_shards(str(tmp_path / "capped" / "decisions")).to_pylist()
    assert code == 0 and summary["status"] == "ok"
    assert len(decisions) == 10 and len({r["image_id"] for r in decisions}) == 10


@pytest.mark.timeout(120)
def test_evaluate_admits_generated_plans_and_judge_queries_under_one_budget(tmp_path, monkeypatch):
    """A generated source's plan queries spend the same cap as the judge: a cap the first plan passes
    stops every other call (exit 3); a rerun with no cap asks each remaining query once."""
    from pipelines.evaluate_job import run_evaluation
    from selfrevision.evaluate.config import EvaluateConfig
    from tests.fakes.openai_server import FakeOpenAIServer
    from tests.test_evaluate_job import KEY, KEY_ENV, make_distill_run, responder

    monkeypatch.setenv(KEY_ENV, KEY)
    run = make_distill_run(tmp_path / "distill", n=4)
    out = tmp_path / "out"
    with FakeOpenAIServer(responder=responder) as server:
        openai = f"{{base_url: '{server.base_url}', api_key_env: {KEY_ENV}}}"
        argv = [f"input={run}", f"output_dir={out}", "wandb.mode=disabled",
                f"judge.model.openai.base_url={server.base_url}", f"judge.model.openai.api_key_env={KEY_ENV}",
                f"sources={{gpt4o: {{kind: generate, model: {{path: gpt-4o, engine: openai, openai: {openai}}}}}}}",
                "comparisons=[{target: gpt4o, baseline: 'tiny-a:p0'}]"]
        code = run_job("evaluate", EvaluateConfig, run_evaluation, [*argv, "run_name=capped",
                                                                    "budget.max_cost_usd=0.000001"])
        first = [r.texts()[-1] for r in server.requests]
        assert code == BUDGET_EXHAUSTED_EXIT
        summary = json.loads((out / "capped" / "summary.json").read_text())
        assert summary["status"] == "budget_exhausted" and summary["budget"]["admitted"] == 1
        assert len(first) == 1 and not first[0].startswith("You will be given")  # one plan, then nothing
        assert summary["cost_usd"] == pytest.approx(summary["budget"]["spent_usd"], abs=1e-6)
        assert summary["cost_usd"] > 1e-6  # the one plan it asked passed the cap

        assert run_job("evaluate", EvaluateConfig, run_evaluation, [*argv, "run_name=rest"]) == 0
    plans = [r.texts()[-1] for r in server.requests if not r.texts()[-1].startswith("You will be given")]
    assert len(plans) == 4 and len(set(plans)) == 4  # every example's plan asked once across both runs
    rest = json.loads((out / "rest" / "summary.json").read_text())
    assert rest["status"] == "ok" and rest["judge_calls"] > 0 and not any("gpt4o" in k for k in rest["plan_errors"])
