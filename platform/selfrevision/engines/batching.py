"""Dynamic batching of awaited calls for an engine that runs one batch at a time (transformers).

Callers await one request each (``generate`` / ``score``); whenever the model is free the batcher
takes the calls waiting that can share a batch with the oldest one (same kind and sampling
settings apart from the seed, or the same choices) up to ``batch_size``, runs them as one batched
sync call in a worker thread and resolves each caller's future. The others wait for the next
free moment, in arrival order. It lives on the engine's :class:`~selfrevision.engines.base.EngineLoop`.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from selfrevision.engines.base import ChatRequest, ChoiceScores, EngineLoop, Generation


@dataclass
class _Waiting:
    group: tuple
    request: ChatRequest
    future: asyncio.Future


class DynamicBatcher:
    """Batches concurrent awaited calls into ``run_generate(requests)`` / ``run_score(requests, choices)``."""

    def __init__(self, loop: EngineLoop, batch_size: int,
                 run_generate: Callable[[Sequence[ChatRequest]], list[Generation]],
                 run_score: Callable[[Sequence[ChatRequest], Sequence[str]], list[ChoiceScores]]) -> None:
        self._loop = loop
        self.batch_size = batch_size
        self._run_generate, self._run_score = run_generate, run_score
        self._waiting: list[_Waiting] = []
        self._worker: asyncio.Task | None = None
        # The sizes of the latest batches run (tests, benchmarks); bounded, as a replica runs for days.
        self.batches: deque[int] = deque(maxlen=1024)

    async def generate(self, request: ChatRequest) -> Generation:
        return await self._loop.run(self._submit(("generate", replace(request.sampling, seed=None)), request))

    async def score(self, request: ChatRequest, choices: Sequence[str]) -> ChoiceScores:
        return await self._loop.run(self._submit(("score", tuple(choices)), request))

    async def _submit(self, group: tuple, request: ChatRequest) -> Any:
        future = asyncio.get_running_loop().create_future()
        self._waiting.append(_Waiting(group, request, future))
        if self._worker is None or self._worker.done():
            self._worker = asyncio.create_task(self._work())
        return await future

    async def _work(self) -> None:
        await asyncio.sleep(0)  # let calls submitted in the same instant join the first batch
        while self._waiting:
            group = self._waiting[0].group
            batch = [w for w in self._waiting if w.group == group][: self.batch_size]
            self._waiting = [w for w in self._waiting if all(w is not b for b in batch)]
            batch = [w for w in batch if not w.future.cancelled()]
            if not batch:
                continue
            requests = [w.request for w in batch]
            self.batches.append(len(batch))
            try:
                if group[0] == "generate":
                    out = await asyncio.to_thread(self._run_generate, requests)
                else:
                    out = await asyncio.to_thread(self._run_score, requests, list(group[1]))
            except Exception as err:  # the whole batch failed: every caller sees it
                for w in batch:
                    if not w.future.done():
                        w.future.set_exception(err)
                continue
            for w, reply in zip(batch, out, strict=True):
                if not w.future.done():
                    w.future.set_result(reply)
