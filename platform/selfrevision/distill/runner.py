"""Run a strategy over many examples, each moving on as soon as its own replies arrive.

Every example's strategy generator is driven by its own asyncio task: it yields the calls of
its next step, the task awaits them together (``asyncio.gather`` over the engine's
``generate_async`` / ``score_choices_async``) and sends the replies straight back, so no
example ever waits on another one's reply. Batching is the engine's business: transformers and
vLLM gather the calls that are waiting at the same moment, openai keeps ``max_concurrency``
requests in flight. :class:`ExampleScheduler` bounds the examples in flight with one semaphore
shared by all its callers (several Ray Data batches of one replica feed the same scheduler),
and, given a budget (:mod:`selfrevision.budget`), asks it before each example takes its slot and
settles the example's cost with it afterwards: a refused example is not run;
:func:`run_examples_async` admits examples from its input continuously (an example that finishes
frees its slot at once, nothing is read ahead of a free slot) and yields results in the order
they finish; :func:`run_examples` is the same as a plain iterator.

An engine error on one call ends only that example (its result carries the error); an engine
that raises fails the whole run, as it means the engine itself is broken.

Times per example: ``wall_time_s`` runs from its admission to its last reply, ``engine_time_s``
is the time its own calls were awaited (the calls of one step overlap, so a step counts once).
Both include queueing inside the engine behind other examples' calls, and the examples'
engine times add up to more than the run's wall time whenever examples overlap. So each example
also carries ``engine_busy_s``, its share of the time its replica's engine had any call in flight
(:class:`BusyClock`): the shares add up to that busy time, which a run's wall time bounds.

:class:`ActiveExample` is one example's strategy driven by replies handed to it; the benchmarks'
reference runners (:mod:`benchmarks.reference_runners`) drive it in their own lock-step way.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator

from selfrevision.budget import Admission, usage
from selfrevision.config.schema import Pricing
from selfrevision.cost import cost_usd
from selfrevision.distill.config import LoopConfig
from selfrevision.distill.results import LoopExample, LoopResult
from selfrevision.distill.session import Call, EngineCallFailed, LoopSession, Reply
from selfrevision.distill.strategies import STRATEGIES
from selfrevision.engines.base import Engine


class ActiveExample:
    """One example in flight: its session, its strategy generator and the calls it waits on.

    Whoever drives it sends each step's replies to :meth:`resume`; ``result`` is set once the
    strategy ends, and until then ``pending`` holds the calls it waits on.
    """

    def __init__(self, example: LoopExample, cfg: LoopConfig) -> None:
        self.session = LoopSession(example, cfg)
        self.started = time.perf_counter()
        self.generator = STRATEGIES[cfg.strategy](self.session)
        self.pending: list[Call] = []
        self.result: LoopResult | None = None
        self.engine_busy_s = 0.0
        self._advance(None)

    def _advance(self, replies: list[Reply] | None) -> None:
        try:
            self.pending = next(self.generator) if replies is None else self.generator.send(replies)
        except StopIteration as stop:
            self._finish(stop.value, None)
        except EngineCallFailed as failure:
            self._finish(None, str(failure))

    def resume(self, replies: list[Reply], engine_time_s: float, engine_busy_s: float = 0.0) -> None:
        self.session.engine_time_s += engine_time_s
        self.engine_busy_s += engine_busy_s
        self._advance(replies)

    def _finish(self, final, error: str | None) -> None:
        s = self.session
        self.pending = []
        self.result = LoopResult(
            example_id=s.example.example_id,
            strategy=s.cfg.strategy,
            request=s.example.request,
            p0=s.p0.text if s.p0 else None,
            final_plan=final.text if final else None,
            improved=bool(final and s.accepted and (s.p0 is None or final.text != s.p0.text)),
            rounds=s.rounds,
            trace=s.trace,
            wall_time_s=time.perf_counter() - self.started,
            engine_time_s=s.engine_time_s,
            p0_parsed=s.p0.parsed if s.p0 else None,
            final_parsed=final.parsed if final else None,
            error=error,
            engine_busy_s=self.engine_busy_s,
        )


# --- the asynchronous runner -----------------------------------------------------------------


class BusyClock:
    """The time an engine has at least one call in flight, shared out among the examples awaiting it.

    Each moment is split equally between the examples awaiting the engine then (a virtual clock that
    advances by ``dt / waiting``), so one example's share is what its awaits accrued, and the shares
    of all examples add up to the engine's busy time: a run's report compares their sum with its wall
    time, which the examples' overlapping ``engine_time_s`` cannot be compared with.
    """

    def __init__(self) -> None:
        self.waiting = 0
        self.virtual = 0.0
        self._last = time.perf_counter()

    def _tick(self) -> None:
        now = time.perf_counter()
        if self.waiting:
            self.virtual += (now - self._last) / self.waiting
        self._last = now

    def enter(self) -> float:
        """An example starts awaiting the engine; the mark :meth:`leave` takes."""
        self._tick()
        self.waiting += 1
        return self.virtual

    def leave(self, mark: float) -> float:
        """The example's await (begun at ``mark``) ended; its share of the busy time meanwhile."""
        self._tick()
        self.waiting -= 1
        return self.virtual - mark


class ExampleScheduler:
    """Runs examples on one engine with at most ``max_active`` in flight across all callers.

    ``await scheduler.run(example)`` waits for a slot (first come, first served), then drives the
    example's strategy to its end. Any number of coroutines of one event loop may call it at
    once, e.g. the concurrent ``__call__``s of an async Ray actor, each holding one batch. With a
    ``budget``, an example holding a slot is first admitted by it (``None``: refused, not run), and
    its tokens at ``pricing`` are settled with it when it ends.
    """

    def __init__(self, engine: Engine, cfg: LoopConfig, max_active: int | None = None, *,
                 budget: Admission | None = None, pricing: Pricing | None = None) -> None:
        self.engine = engine
        self.cfg = cfg
        self.max_active = max_active or cfg.max_active
        self.active = 0  # examples holding a slot now
        self.budget = budget
        self.pricing = pricing
        self.busy = BusyClock()
        self._slots = asyncio.Semaphore(self.max_active)

    async def run(self, example: LoopExample) -> LoopResult | None:
        async with self._slots:
            if self.budget is not None and not await self.budget.admit():
                return None
            result = await self._drive(example)
            if self.budget is not None:
                await self.budget.settle(usage(result.n_calls, result.prompt_tokens, result.completion_tokens,
                                               cost_usd(self.pricing, result.prompt_tokens, result.completion_tokens)))
            return result

    async def _drive(self, example: LoopExample) -> LoopResult:
        """The example's strategy, each step's calls awaited together, to its result."""
        self.active += 1
        try:
            item = ActiveExample(example, self.cfg)
            while item.result is None:
                start, mark = time.perf_counter(), self.busy.enter()
                try:
                    if len(item.pending) == 1:  # most steps: awaited directly, no task to schedule
                        replies = [await self._reply(item.pending[0])]
                    else:
                        replies = list(await asyncio.gather(*(self._reply(call) for call in item.pending)))
                finally:
                    share = self.busy.leave(mark)
                item.resume(replies, time.perf_counter() - start, share)
            return item.result
        finally:
            self.active -= 1

    async def _reply(self, call: Call) -> Reply:
        if call.kind == "score":
            return await self.engine.score_choices_async(call.request, call.choices)
        return await self.engine.generate_async(call.request)


async def _from_sync(examples: Iterable[LoopExample]) -> AsyncIterator[LoopExample]:
    for example in examples:
        yield example


async def run_examples_async(
    engine: Engine,
    examples: Iterable[LoopExample] | AsyncIterable[LoopExample],
    cfg: LoopConfig,
    *,
    max_active: int | None = None,
) -> AsyncIterator[LoopResult]:
    """Run ``cfg.strategy`` on every example, yielding each result as soon as it is done.

    ``max_active`` overrides ``cfg.max_active``. The next example is read only when a slot is
    free, so memory is bounded by ``max_active``, not by the input. Examples finishing at the
    same moment come out in the order they were admitted. Closing the iterator early cancels
    the examples still in flight.
    """
    scheduler = ExampleScheduler(engine, cfg, max_active)
    source = aiter(examples) if isinstance(examples, AsyncIterable) else aiter(_from_sync(examples))
    order: dict[asyncio.Task, int] = {}
    running: set[asyncio.Task] = set()
    exhausted = False
    try:
        while True:
            while not exhausted and len(running) < scheduler.max_active:
                try:
                    example = await anext(source)
                except StopAsyncIteration:
                    exhausted = True
                    break
                task = asyncio.create_task(scheduler.run(example))
                order[task] = len(order)
                running.add(task)
            if not running:
                return
            done, running = await asyncio.wait(running, return_when=asyncio.FIRST_COMPLETED)
            for task in sorted(done, key=order.pop):
                yield task.result()
    finally:
        for task in running:
            task.cancel()
        await asyncio.gather(*running, return_exceptions=True)


def run_examples(
    engine: Engine,
    examples: Iterable[LoopExample],
    cfg: LoopConfig,
    *,
    max_active: int | None = None,
) -> Iterator[LoopResult]:
    """:func:`run_examples_async` as a plain iterator, on an event loop of its own.

    For code without a running event loop (scripts, Ray Data's sync actors, threads). Inside a
    running loop it refuses with a :class:`RuntimeError` instead of blocking that loop: use
    ``async for result in run_examples_async(...)`` or :class:`ExampleScheduler` there. Between
    two results the examples in flight wait for the caller, while the engine keeps working on
    the calls it already has.
    """
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return _stream(run_examples_async(engine, examples, cfg, max_active=max_active))
    raise RuntimeError("run_examples was called inside a running event loop, which it would block; "
                       "use `async for result in run_examples_async(...)` there")


def _stream(results: AsyncIterator[LoopResult]) -> Iterator[LoopResult]:
    loop = asyncio.new_event_loop()
    try:
        while True:
            try:
                yield loop.run_until_complete(anext(results))
            except StopAsyncIteration:
                return
    finally:
        loop.run_until_complete(results.aclose())
        loop.run_until_complete(loop.shutdown_default_executor())
        loop.close()
