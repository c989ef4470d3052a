"""The benchmark suites that need vLLM, at a tiny scale: ``engines``, and the ``distill`` suite's
comparison with the platform's loop on vLLM. They run end to end and their reports mean what they say."""

from __future__ import annotations

import pytest

from tests.vllm.cpu_vllm import needs_vllm

pytestmark = needs_vllm


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_engines_suite_compares_equal_work_and_reads_vllms_prefix_counters():
    from benchmarks import engines

    report = engines.run(scale=0.25, reps=1)
    assert report["examples"] == 2
    assert report["same_calls_on_both_engines"]
    assert all(rate > 0 for rate in report["examples_per_s"].values())
    cached, uncached = report["prefix_caching"]["with"], report["prefix_caching"]["without"]
    assert report["prefix_caching"]["reduced_prefill"]
    assert cached["prompt_tokens"] == uncached["prompt_tokens"] == report["runs"]["vllm"]["totals"]["prompt_tokens"]
    assert cached["computed"] + cached["hits"] == cached["prompt_tokens"]
    assert uncached["computed"] == uncached["prompt_tokens"] and uncached["hits"] == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_distill_suite_on_vllm_gives_the_reference_plans(tiny_qwen_path):
    from benchmarks import distill

    report = distill.run_vllm_worker(tiny_qwen_path, n=2, max_tokens=8, reps=1)
    # vLLM's greedy tokens are transformers' (one-at-a-time, image re-processed every call): same plans.
    assert report["same_outputs"] is True and report["errors"] == 0
    assert report["examples"] == 2 and report["calls"] == 2 * (1 + 3 * 2)
    assert report["ratio"] > 0 and len(report["platform_s"]) == len(report["reference_s"]) == 1
    # vLLM keeps no image cache of ours; the reference style re-processes the image for every call.
    assert report["images_processed_per_run"] == {"platform": 0, "reference": report["calls"]}
    # How busy the platform kept vLLM: both examples in it at nearly every step; the ceiling is the
    # reference's time over the time the run spent inside vLLM's steps.
    steps = report["engine_steps"]
    assert steps["whole"]["steps"] >= 7 and 1 < steps["whole"]["mean_in_flight"] <= 2
    assert 0 < steps["platform_busy_s"][0] <= report["platform_s"][0]
    # Each call is one request added between steps, in the stepping thread: steps and adding fit in the run.
    assert steps["whole"]["added"] == report["calls"] and steps["platform_adding_s"][0] > 0
    assert steps["platform_busy_s"][0] + steps["platform_adding_s"][0] <= report["platform_s"][0]
    assert steps["ratio_ceiling"] == round(report["reference_s"][0] / steps["platform_busy_s"][0], 3)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_gpu_script_on_vllm_reports_how_full_the_loop_keeps_the_batch(tmp_path):
    """The GPU script's vLLM run, dried on CPU: the loop over twice ``max_num_seqs`` examples keeps
    vLLM's running batch near full until the last example is admitted."""
    import json

    from tests.support.gpu_script import load_gpu_script

    bench = load_gpu_script()
    output = tmp_path / "gpu.json"
    assert bench.main(["--cpu", "--engine", "vllm", "--sizes", "tiny", "--batches", "1", "--max-tokens", "3",
                       "--image-side", "112", "--loop-examples", "2", "--loop-max-tokens", "4", "--reps", "1",
                       "--out", str(output)]) == 0
    result = json.loads(output.read_text())["sizes"]["tiny"]
    assert result["engine"] == "vllm" and result["loop"]["same_outputs"] is True
    occupancy = result["occupancy"]
    assert occupancy["examples"] == 2 * occupancy["max_active"] == 2 * occupancy["steady"]["max_num_seqs"]
    assert occupancy["errors"] == 0
    steady, whole = occupancy["steady"], occupancy["whole"]
    assert 0 < steady["steps"] < whole["steps"]
    # Each example always has a call in vLLM but between two of its calls: far above half full.
    assert steady["seqs_share"] > 0.6 and steady["seqs_share"] >= whole["seqs_share"]
