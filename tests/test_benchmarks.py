"""The benchmark harness at a tiny scale, end to end, so that it cannot rot: the distill and
efficiency suites through ``jobs/benchmark.py``, and the GPU script's CPU dry run."""

from __future__ import annotations

import json
import math
import os
import runpy
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from tests.support.gpu_script import load_gpu_script

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_benchmark_job_runs_the_distill_and_efficiency_suites(tmp_path):
    output = tmp_path / "bench.json"
    # The distill suite's vLLM side runs in the vLLM environment's tests (tests/vllm): here it is absent.
    env = {**os.environ, "RAY_DISABLE_DOCKER_CPU_WARNING": "1", "RAY_USAGE_STATS_ENABLED": "0",
           "SELFREVISION_VLLM_PYTHON": str(tmp_path / "no-vllm" / "python")}
    command = ["jobs/benchmark.py", "distill", "efficiency", "scale=0.125", "reps=1", f"output={output}"]
    proc = subprocess.run([sys.executable, *command], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "distill.ratio" in proc.stdout and "efficiency.engine_share" in proc.stdout  # the printed table
    report = json.loads(output.read_text())
    assert report["config"] == {"suites": ["distill", "efficiency"], "scale": 0.125, "reps": 1}
    assert report["machine"]["torch"] == torch.__version__

    distill = report["suites"]["distill"]
    assert distill["same_outputs"] is True and distill["errors"] == 0
    assert distill["ratio"] > 0 and distill["fast_per_s"] > 0 and len(distill["reference_s"]) == 1
    # The contenders differ in what the suite says: the platform processes each image once, the
    # reference style once per call; every stage of Criticize-Revise-Verify ran.
    assert distill["images_processed_per_run"] == {"platform": distill["examples"],
                                                   "reference": distill["calls"]}
    assert set(distill["calls_by_stage"]) == {"initial_plan", "critique", "revise", "verify"}
    assert distill["vllm"]["skipped"].startswith("no vLLM environment")

    efficiency = report["suites"]["efficiency"]
    loop, worker = efficiency["loop"], efficiency["worker"]
    assert 0 < loop["engine_share"] <= 1 and 0 < worker["engine_share"] <= 1
    assert efficiency["engine_share"] == worker["engine_share"]
    # Same examples and loop through the job's worker: the same engine requests, each awaited on its
    # own (p0, then two attempts of critique, revise, verify: 7 per example, 2 examples at this scale).
    assert loop["engine_calls"] == worker["engine_calls"] == 2 * (1 + 3 * 2)


def test_the_peers_ceiling_figures_say_where_the_platforms_time_went():
    """``peers.loop_vllm.distill_vllm`` from the distill suite's vLLM figures: the share of the
    ceiling reached, and the median run's wall time split into steps, adding requests and the rest
    (that run's own figures, which add up, not the medians of each)."""
    from benchmarks.peers_vllm import ceiling_figures

    report = {"ratio": 4.5, "same_outputs": True, "platform_s": [1.8, 1.7, 2.0], "reference_s": [8.0, 7.6, 8.2],
              "engine_steps": {"ratio_ceiling": 5.0, "platform_busy_s": [1.4, 1.5, 1.6],
                               "platform_adding_s": [0.125, 0.1, 0.15]}}
    figures = ceiling_figures(report)
    assert figures["ceiling_share"] == 0.9 and figures["ratio_ceiling"] == 5.0 and figures["same_outputs"] is True
    assert figures["platform_time_s"] == {"wall": 1.8, "in_steps": 1.4, "adding_requests": 0.125, "rest": 0.275}
    assert ceiling_figures({"ratio": 4.5})["ceiling_share"] is None  # no vLLM steps counted: no ceiling


def test_benchmark_job_names_a_suites_parts_and_refuses_unknown_ones(monkeypatch, tmp_path):
    """``peers.loop_vllm`` runs one part of a suite with parts, and the file holds it; a part of a
    suite without, or an unknown part, is refused with the names it knows."""
    benchmark = SimpleNamespace(**runpy.run_path(str(REPO / "jobs" / "benchmark.py")))
    monkeypatch.setenv("SELFREVISION_VLLM_PYTHON", str(tmp_path / "no-vllm" / "python"))
    assert benchmark.main(["peers.loop_vllm", "reps=1", f"output={tmp_path / 'bench.json'}"]) == 0
    peers = json.loads((tmp_path / "bench.json").read_text())["suites"]["peers"]
    assert peers["loop_vllm"]["skipped"].startswith("no vLLM environment") and "loop" not in peers
    assert peers["targets"]["single_shot"]["value"] is None and peers["reps"] == 1
    assert benchmark._selection(["peers.loop_vllm", "peers.single_shot", "export"]) == (
        {"peers": ("loop_vllm", "single_shot"), "export": None}, [])
    assert benchmark._selection(["peers", "peers.loop"]) == ({"peers": None}, [])
    assert benchmark._selection(["peers.nope", "export.part", "nosuite"])[1] == ["peers.nope", "export.part", "nosuite"]
    assert benchmark.main(["peers.nope"]) == 2


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_latency_suite_measures_both_runners_against_the_delayed_server():
    """The ``latency`` suite's measurement at a tiny scale (24 examples, 8 lanes, 0.1 s median delay);
    ``jobs/benchmark.py latency`` runs the same at 256 examples, 64 lanes, 0.4 s."""
    from benchmarks import SUITES, latency
    from benchmarks.reference_runners import run_examples_lockstep
    from selfrevision.distill import run_examples

    assert "latency" in SUITES
    overlapped, stepped = (latency.measure(runner, examples=24, lanes=8, median_s=0.1)
                           for runner in (run_examples, run_examples_lockstep))
    assert overlapped["examples"] == stepped["examples"] == 24
    assert overlapped["errors"] == stepped["errors"] == 0
    # Replies and delays depend on the request alone: both runners make the same calls, and the
    # lock-step one waits, at every step, for the slowest of them.
    assert overlapped["calls"] == stepped["calls"] >= 24 * 4
    assert overlapped["wall_s"] < stepped["wall_s"]
    mean = latency.capped_lognormal_mean(0.1, latency.SIGMA, latency.CAP_S)
    assert overlapped["steady"]["lane_limit_calls_per_s"] == pytest.approx(8 / mean, rel=1e-3)
    for part in ("steady", "ramp_down", "whole_run"):
        assert 0 < overlapped[part]["busy_share"] <= 1 and 0 < stepped[part]["busy_share"] <= 1
    assert overlapped["whole_run"]["calls"] == overlapped["calls"]


def test_capped_lognormal_mean_matches_sampling():
    from statistics import NormalDist

    from benchmarks.latency import capped_lognormal_mean

    draws = [min(0.4 * math.exp(0.6 * NormalDist().inv_cdf((i + 0.5) / 20000)), 1.0) for i in range(20000)]
    assert capped_lognormal_mean(0.4, 0.6, 1.0) == pytest.approx(sum(draws) / len(draws), rel=1e-3)
    assert capped_lognormal_mean(0.4, 0.6, 5.0) == pytest.approx(0.4 * math.exp(0.18), rel=1e-3)


def test_engine_steps_splits_the_steady_state_from_the_ramp_down():
    """Over 6 examples, 4 in flight, steady state ends with the 3rd result (the first to finish
    after the last admission); vLLM's step totals are summarised for that window and the whole."""
    from benchmarks.distill import engine_steps, steady_end
    from selfrevision.engines.vllm_engine import StepStats

    assert [steady_end(n, 4) for n in (1, 4, 6)] == [1, 1, 3]

    class Stepping:
        stats = StepStats(max_num_seqs=4)

        def step_stats(self):
            return self.stats

    engine = Stepping()

    def results():  # before each result, 10 steps with 4, 4, 4, 3, 2, 1 requests in vLLM
        for in_flight in (4, 4, 4, 3, 2, 1):
            for _ in range(10):
                engine.stats = engine.stats.after_step(in_flight, 0.01)
            yield in_flight

    into: dict[str, list] = {"whole": [], "steady": []}
    assert engine_steps(engine, results(), 6, 4, into) == [4, 4, 4, 3, 2, 1]
    (steady,), (whole,) = into["steady"], into["whole"]
    assert steady == {"steps": 30, "busy_s": 0.3, "mean_in_flight": 4.0, "mean_seqs": 4.0, "max_num_seqs": 4,
                      "seqs_share": 1.0, "full_steps_share": 1.0, "added": 0, "adding_s": 0.0}
    assert whole["steps"] == 60 and whole["mean_seqs"] == 3.0 and whole["full_steps_share"] == 0.5
    assert StepStats(4, steps=1).after_step(9, 0.5) - StepStats(4, steps=1) == StepStats(4, 1, 0.5, 9, 4, 1)
    # Requests added between steps, and the time that took, count apart from the steps.
    first = StepStats(4).after_adding(3, 0.25)
    window = first.after_step(3, 0.5).after_adding(2, 0.125) - first
    assert (window.steps, window.busy_s, window.added, window.adding_s) == (1, 0.5, 2, 0.125)
    plain = object()  # an engine without step totals (transformers): results pass through untouched
    assert engine_steps(plain, iter([1, 2]), 2, 2, into) == [1, 2] and len(into["whole"]) == 1


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU dry run")
def test_gpu_script_dry_run_on_the_tiny_model(tmp_path, capsys):
    from benchmarks import gpu

    assert gpu.run(scale=0.1, reps=1) == {"skipped": "no GPU"}
    bench = load_gpu_script()
    assert bench.main([]) == 2  # no GPU and no --cpu: refuses instead of running for hours
    output = tmp_path / "gpu.json"
    assert bench.main(["--cpu", "--sizes", "tiny", "--batches", "1", "2", "--max-tokens", "3",
                       "--image-side", "112", "--loop-examples", "2", "--loop-max-tokens", "4", "--reps", "1",
                       "--out", str(output)]) == 0
    # One line per size as soon as it is measured (libraries may print their own lines around it,
    # e.g. DeepSpeed's accelerator notice when this test is the first to import it).
    (line, *_) = [line for line in capsys.readouterr().out.splitlines() if line.startswith('{"size"')]
    assert json.loads(line)["size"] == "tiny"
    result = json.loads(output.read_text())["sizes"]["tiny"]
    assert result["dtype"] == "float32" and result["device"] == "cpu"
    for n in (1, 2):
        batch = result["generation"][f"batch_{n}"]
        assert batch["errors"] == 0 and 0 < batch["completion_tokens"] <= 3 * n and batch["tokens_per_s"] > 0
    assert result["generation"]["batch_1"]["speedup"] == 1.0
    loop = result["loop"]
    assert loop["same_outputs"] is True and loop["examples"] == 2 and loop["ratio"] > 0
    assert loop["images_processed_per_run"] == {"platform": 2, "reference": loop["calls"]}


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_overhead_suite_at_a_tiny_scale():
    """Both jobs with the instant engine double: every item accounted for, shards and resume scan."""
    from benchmarks import overhead

    report = overhead.run(scale=0.001)  # distill over 20 and 160 examples, prepare over 160 images
    assert set(report["distill"]) == {"20", "160"}
    for n, run in report["distill"].items():
        assert run["done"] == int(n) and run["errors"] == 0 and run["calls_per_example"] == 4  # crv, accepted
        assert run["resume_ids"] == int(n) and run["shards"]["count"] >= int(n) // 64
        assert run["resume_scan_s"] < run["wall_s"]  # reading the ids back costs a fraction of writing them
        assert run["peak_rss"]["total_mb"] > run["peak_rss"]["driver_mb"] > 0
    prepare = report["prepare"]
    assert prepare["kept"] + prepare["filtered"] + prepare["errors"] == prepare["images"] == 160
    assert prepare["pairs"] == 3 * prepare["kept"] and prepare["shards"]["pairs"]["count"] >= 1
    assert set(report["meets_target"]) == set(report["targets"]) == set(report["figures"])


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_latency_through_the_distill_job_at_a_tiny_scale():
    """The delayed server through the whole job, both contenders; lane shares are shares."""
    from benchmarks import latency_job

    report = latency_job.run(scale=8 / latency_job.EXAMPLES)
    for name in ("job", "one_batch"):
        run = report[name]
        assert run["examples"] == 8 and run["errors"] == 0 and run["calls"] >= 8 * 4
        for window in ("steady", "ramp_down", "whole_run"):
            assert 0 <= run[window]["busy_share"] <= 1
        assert run["whole_run"]["calls"] == run["calls"]
    # One batch of 16 at a time can never hold more than 16 of the 64 lanes.
    assert report["one_batch"]["whole_run"]["busy_share"] <= 16 / 64


def test_the_ray_data_llm_chain_makes_the_platforms_calls_and_plans():
    """The chained-processor ``crv`` of the peers suite, driven step by step without Ray, against the
    platform's loop on the same scripted replies (empty critiques, unparsed revisions, raw first
    plans and both verdicts among them): the same requests, replies and final plans."""
    import hashlib
    from collections import Counter

    from benchmarks.peers_chain import advance, chain_steps, request_for, start_row, wants
    from selfrevision.distill import LoopConfig, LoopExample, run_examples
    from tests.fakes.scripted_engine import ScriptedEngine, prompt_name

    def reply(text: str, seed) -> str:
        draw = hashlib.blake2b(f"{text}|{seed}".encode(), digest_size=2).digest()[0] % 10
        return {"initial_plan": "just go" if draw == 0 else f"<plan>1. Go to spot {draw}.</plan>",
                "critique": "" if draw < 2 else f"<critic>Spot {draw} is vague.</critic>",
                "revise": "no plan here" if draw < 2 else f"<plan>1. Walk to spot {draw}.</plan>",
                "verify": "yes" if draw < 3 else "no"}[prompt_name(text)]

    cfg = LoopConfig(strategy="crv", revisions_per_round=2, max_rounds=2, temperature=0.5, max_tokens=40)
    examples = [LoopExample(f"ex{i}", None, f"Tidy up the room, part {i}") for i in range(24)]
    engine = ScriptedEngine(replies=lambda call: reply(call.prompt, call.sampling.seed))
    platform = {r.example_id: (r.final_plan, [s.output for s in r.trace]) for r in run_examples(engine, examples, cfg)}
    sent = Counter((c.prompt, c.sampling.temperature, c.sampling.top_p, c.sampling.max_tokens, c.sampling.seed)
                   for c in engine.calls)

    rows, asked = [start_row(e.example_id, e.request, None) for e in examples], Counter()
    for step in chain_steps(cfg):
        for i, row in enumerate(rows):
            if wants(row, step):
                call = request_for(row, step, cfg)
                asked[(call.text, call.temperature, call.top_p, call.max_tokens, call.seed)] += 1
                rows[i] = advance(row, step, reply(call.text, call.seed), cfg)
    assert len(chain_steps(cfg)) == 1 + 3 * 2 * 2
    assert asked == sent and sum(sent.values()) > 4 * len(examples)
    assert {r["example_id"]: (r["final_plan"], json.loads(r["replies"])) for r in rows} == platform
    assert all(row["next"] == "done" for row in rows)
    # Every path of the loop was taken: accepted, rejected throughout, failed critique or revision.
    outputs = [reply_ for _, replies in platform.values() for reply_ in replies]
    assert {"yes", "no", "", "no plan here", "just go"} <= set(outputs)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_peers_suite_against_ray_data_llm_at_a_tiny_scale(monkeypatch, tmp_path):
    """``jobs/benchmark.py peers``'s suite at a tiny scale (2 lanes, 4 images, 4 examples, the loop cut
    to one attempt: a 4-processor chain): both contenders make the same requests and reach the same
    decisions and plans, and the report has every figure. Its vLLM part runs in tests/vllm."""
    from benchmarks import SUITES, peers

    assert "peers" in SUITES
    monkeypatch.setattr(peers, "LOOP", {"max_rounds": 1, "revisions_per_round": 1})
    monkeypatch.setenv("SELFREVISION_VLLM_PYTHON", str(tmp_path / "no-vllm" / "python"))
    saved: list[list[str]] = []  # the parts each save had, as jobs/benchmark.py rewrites its file
    report = json.loads(json.dumps(peers.run(scale=1 / 256, reps=1, save=lambda r: saved.append(
        [part for part in peers.PARTS if part in r]))))
    assert saved == [["single_shot"], ["single_shot", "loop"], ["single_shot", "loop", "loop_vllm"]]
    single, loop = report["single_shot"], report["loop"]
    assert single["images"] == 4 and loop["examples"] == 4 and single["lanes"] == loop["lanes"] == 2
    for part in (single, loop):
        # The platform never has more requests in flight than its lanes; Ray Data LLM, set to the same
        # number of actors, can (several batches of one actor task at once: benchmarks/peers.py).
        assert part["platform"]["max_in_flight"] <= part["lanes"] and part["platform"]["whole_run"]["busy_share"] <= 1
        assert part["same_requests"] is True and part["same_outputs"] is True and part["ratio"] > 0
        for side in ("platform", "ray_data_llm"):
            figures = part[side]
            assert figures["calls"] == part["platform"]["calls"] and len(figures["wall_s"]) == 1
            assert figures["max_in_flight"] >= 1
            assert figures["whole_run"]["busy_share"] > 0
            assert 0 <= figures["no_call_in_flight_s"] <= figures["median_wall_s"]
            assert figures["peak_rss_mb"]["total_mb"] > 0
    # Every image is filtered once; the kept ones get one goals call each. Steady state: until the
    # last filter call went out.
    assert single["platform"]["calls"] == 4 + single["kept"] and single["platform"]["calls_per_s"] > 0
    assert 0 <= single["platform"]["steady"]["busy_share"] <= 1 and single["ray_data_llm"]["steady"]["busy_share"] >= 0
    # p0, critique, revise, verify per example: the server always gives a plan and a critique.
    assert loop["processors"] == 4 and loop["platform"]["calls"] == 4 * 4 and loop["platform"]["examples_per_s"] > 0
    steps = loop["ray_data_llm"]["chain_steps"]
    assert [s["step"] for s in steps["per_step"]] == ["initial_plan", "critique_1", "revise_1", "verify_1"]
    assert all(s["rows"] == 4 and s["to_first_call_s"] >= 0 and s["calls_s"] > 0 for s in steps["per_step"])
    assert report["loop_vllm"]["skipped"].startswith("no vLLM environment")
    targets = report["targets"]
    assert set(targets) == {"single_shot", "loop", "loop_vllm", "ceiling_share"}
    assert isinstance(targets["single_shot"]["met"], bool) and isinstance(targets["loop"]["met"], bool)
    assert targets["loop_vllm"]["met"] is None and targets["ceiling_share"]["met"] is None
    assert report["machine"]["ray"] and len(report["load_average"]["start"]) == 3


@pytest.mark.timeout(240)
def test_batch_suite_prices_batch_mode_at_half_the_sync_cost_at_a_tiny_scale(ray_local):
    """The ``batch`` suite at 20 images; ``jobs/benchmark.py batch`` runs it at 1,000."""
    from benchmarks import SUITES, batch

    assert "batch" in SUITES
    report = batch.run(scale=0.02, reps=1)
    sync, batched = report["modes"]["sync"], report["modes"]["batch"]
    assert report["images"] == 20 and report["batches_created"] >= 2  # the filter's and the goals'
    assert {k: sync[k] for k in ("kept", "filtered", "errors", "pairs", "calls")} == {
        k: batched[k] for k in ("kept", "filtered", "errors", "pairs", "calls")}
    assert report["batch_cost_ratio"] == pytest.approx(0.5, abs=1e-3) and sync["cost_usd"] > 0


def test_export_suite_at_a_tiny_scale():
    """The ``export`` suite over 16 and 160 examples; ``jobs/benchmark.py export`` runs 16K and 160K."""
    from benchmarks import SUITES, export

    assert "export" in SUITES
    report = export.run(scale=0.001)
    for n, figures in report["runs"].items():
        assert sum(figures["exported"].values()) == int(n) and figures["files"] >= 2  # train and dev
        assert figures["peak_rss_mb"] > 0 and figures["rows_per_s"] > 0
    assert set(report["meets_target"]) == set(report["targets"]) == set(report["figures"])
