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
