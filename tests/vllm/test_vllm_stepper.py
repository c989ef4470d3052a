"""The vLLM engine's stepping thread over a scripted engine: what it counts as added between steps.

Needs vLLM importable (its request-output kind), not a model: the scripted ``llm`` stands in for
:class:`vllm.LLM`, so the order of events (a request cancelled while another is being added) is
fixed instead of raced.
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest


class ScriptedEngine:
    """``llm.llm_engine``: the first request's ``add_request`` waits for ``release``; every step
    finishes every request it holds."""

    def __init__(self) -> None:
        self.adding, self.release = threading.Event(), threading.Event()
        self.requests: list[str] = []

    def add_request(self, request_id, prompt, params) -> None:
        self.requests.append(request_id)
        if len(self.requests) == 1:
            self.adding.set()
            assert self.release.wait(10)

    def step(self):
        finished, self.requests = self.requests, []
        return [SimpleNamespace(request_id=rid, finished=True) for rid in finished]

    def abort_request(self, ids) -> None:
        raise AssertionError(f"nothing was added to abort: {ids}")


@pytest.mark.timeout(60)
def test_a_request_cancelled_before_it_is_added_is_neither_handed_to_vllm_nor_counted():
    from selfrevision.engines.vllm_engine import _Stepper

    engine = ScriptedEngine()
    llm = SimpleNamespace(llm_engine=engine, _preprocess_cmpl_one=lambda prompt, _: prompt)
    stepper = _Stepper(llm, (ValueError,), max_num_seqs=4)
    try:
        first = stepper.submit({"prompt_token_ids": [1]}, SimpleNamespace())
        assert engine.adding.wait(10)  # the thread is inside the first request's add_request
        second = stepper.submit({"prompt_token_ids": [2]}, SimpleNamespace())
        assert second.cancel()  # still in the inbox: the thread has not taken it
        engine.release.set()
        assert first.result(10).request_id == "sr-0"
        third = stepper.submit({"prompt_token_ids": [3]}, SimpleNamespace())
        assert third.result(10).request_id == "sr-1"  # the cancelled one never took an id
    finally:
        stepper.close()
    stats = stepper.stats
    assert (stats.added, stats.steps) == (2, 2)
    assert stats.adding_s > 0
