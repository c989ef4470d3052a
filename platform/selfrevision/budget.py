"""Spending control for the jobs that pay for model calls: a budget that admits inputs, and the
estimate that projects a whole run from a sample (docs/job-contract.md, "Cost").

**Budget.** An input (a distill example, a prepare image, a judge query) is *admitted* before its
first call and *settled* with what its calls cost when it ends. An admission reserves the expected
cost of one input (the mean of those settled so far) for every input still in flight, and a new one
is admitted only while ``spent + reserved + expected <= max_cost_usd``; before any input has settled,
one at a time (the first one's cost is unknown; in Batch API mode that one is asked synchronously,
so the first batch is not a batch of one that every other input waits for). The first refusal is final (the budget is
*exhausted*): nothing new starts, the inputs in flight finish and are written, and the job ends with
status ``budget_exhausted``. The spend therefore stops within about one input's cost of the cap.
Calls made for an input after its admission point (prepare's goals on a second model) are
*charged* without an admission of their own.

One budget per job, shared by all its admission points: a plain :class:`Budget` where they all run
in one process (evaluate's judge, in the driver), else one small async Ray actor
(:func:`shared_budget`) that every replica of every pool asks before an input, one round trip beside
a model call's many; the driver reads its state when the pipeline ends. A driver-side stop (ceasing
to consume the stream) would instead cancel the batches in flight, paying for examples never written.

**Estimate.** :func:`sample_indices` draws the seeded sample a job runs in estimate mode; its budget
then records every settled input's usage, and :func:`project` scales them to the whole input, with
a bootstrap interval over the sampled inputs.
"""

from __future__ import annotations

import asyncio
import random
import time
from typing import Any, Protocol

USAGE_KEYS = ("calls", "prompt_tokens", "completion_tokens", "cost_usd")
# The error of an input the budget refused (an evaluate answer), and the reason of a prepare row.
BUDGET_EXHAUSTED = "budget_exhausted"


class Admission(Protocol):
    """What an admission point asks before an input and tells after it: a :class:`Budget` or a
    :class:`SharedBudget`."""

    async def admit(self) -> bool: ...

    async def pricing(self) -> bool: ...

    async def settle(self, used: dict[str, Any]) -> None: ...


def usage(calls: int, prompt_tokens: int, completion_tokens: int, cost_usd: float | None) -> dict[str, Any]:
    """What one input's calls used, as a budget settles it and an estimate projects it."""
    return dict(zip(USAGE_KEYS, (calls, prompt_tokens, completion_tokens, cost_usd), strict=True))


class Budget:
    """One job's spending cap, shared by its admission points (see the module docstring).

    ``spent`` is what earlier starts of the run already cost; ``record`` keeps every settled usage
    (the estimate's sample). Without a cap every input is admitted, and only the tally is kept.
    """

    def __init__(self, max_cost_usd: float | None = None, spent: float = 0.0, record: bool = False) -> None:
        self.max_cost_usd = max_cost_usd
        self.spent = spent
        self.record = record
        self.items: list[dict[str, Any]] = []
        self.in_flight = self.settled = self.refused = 0
        self.settled_cost = 0.0
        self.exhausted = False
        self.first_admitted = self.last_settled = None  # when spending began and last moved (time.time())
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed: asyncio.Condition | None = None  # of the running event loop (an asker runs one per ask)

    def _condition(self) -> asyncio.Condition:
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            self._loop, self._changed = loop, asyncio.Condition()
        return self._changed

    def _decision(self) -> bool | None:
        """Admit (True), refuse (False) or wait for an input in flight to settle (None)."""
        if self.max_cost_usd is None:
            return True
        if self.exhausted or self.spent >= self.max_cost_usd:
            return False
        if not self.settled:
            return True if self.in_flight == 0 else None
        expected = self.settled_cost / self.settled
        return self.spent + (self.in_flight + 1) * expected <= self.max_cost_usd

    async def admit(self) -> bool:
        """Whether a new input may start; a refusal exhausts the budget for good."""
        changed = self._condition()
        async with changed:
            await changed.wait_for(lambda: self._decision() is not None)
            if self._decision():
                self.in_flight += 1
                self.first_admitted = self.first_admitted or time.time()
                return True
            self.exhausted = True
            self.refused += 1
            return False

    async def pricing(self) -> bool:
        """Whether the input just admitted is the one that prices the rest (a cap, nothing settled yet):
        the others wait for it, so a caller in Batch API mode asks it synchronously."""
        return self.max_cost_usd is not None and not self.settled

    async def settle(self, used: dict[str, Any]) -> None:
        """An admitted input ended, having used ``used`` (:func:`usage`)."""
        self.in_flight -= 1
        self.settled += 1
        self.settled_cost += used["cost_usd"] or 0.0
        await self.charge(used)

    async def charge(self, used: dict[str, Any]) -> None:
        """Calls made for an input admitted elsewhere (or for none): spent, but no admission ends."""
        self.spent += used["cost_usd"] or 0.0
        self.last_settled = time.time()
        if self.record:
            self.items.append(dict(used))
        changed = self._condition()
        async with changed:
            changed.notify_all()

    async def state(self) -> dict[str, Any]:
        """(:meth:`snapshot`, for a Ray actor's callers.)"""
        return self.snapshot()

    def snapshot(self) -> dict[str, Any]:
        """What the job's summary says about its budget (and, when recording, the settled usages)."""
        out = {"max_cost_usd": self.max_cost_usd, "spent_usd": round(self.spent, 6), "admitted": self.settled
               + self.in_flight, "refused": self.refused, "exhausted": self.exhausted}
        if not self.record:
            return out
        active = (self.last_settled or 0.0) - (self.first_admitted or self.last_settled or 0.0)
        return {**out, "items": list(self.items), "active_s": round(max(active, 0.0), 3)}


class SharedBudget:
    """A :class:`Budget` living in a Ray actor, with the same awaitable methods; picklable, so the
    driver hands it to every replica (``fn_constructor_kwargs``) and reads it with :meth:`final_state`."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor

    async def admit(self) -> bool:
        return await self.actor.admit.remote()

    async def pricing(self) -> bool:
        return await self.actor.pricing.remote()

    async def settle(self, used: dict[str, Any]) -> None:
        await self.actor.settle.remote(used)

    async def charge(self, used: dict[str, Any]) -> None:
        await self.actor.charge.remote(used)

    def final_state(self) -> dict[str, Any]:
        """The budget's state (from the driver, once the pipeline has ended); the actor is then ended."""
        import ray

        try:
            return ray.get(self.actor.state.remote())
        finally:
            ray.kill(self.actor)


def shared_budget(max_cost_usd: float | None, spent: float = 0.0, record: bool = False) -> SharedBudget | None:
    """The job's budget as a Ray actor (Ray must be up), or ``None`` when there is nothing to control."""
    if max_cost_usd is None and not record:
        return None
    import ray

    actor = ray.remote(num_cpus=0, max_concurrency=1000)(Budget).remote(max_cost_usd, spent, record)
    return SharedBudget(actor)


def sample_entry(state: dict[str, Any], unit: str, population: int, sampled: int) -> dict[str, Any]:
    """The ``estimate`` entry of a job's summary from its recording budget's ``state``: the usages of its
    ``sampled`` of ``population`` inputs and how long they were in flight, as :func:`project` reads them."""
    return {"unit": unit, "population": population, "sampled": sampled, "items": state["items"],
            "active_s": state["active_s"]}


def sample_indices(n: int, k: int, seed: int) -> list[int]:
    """``k`` of ``range(n)`` drawn with ``seed``, in order (all of them when ``k >= n``)."""
    return sorted(random.Random(seed).sample(range(n), min(k, n)))


def project(items: list[dict[str, Any]], population: int, sampled: int, wall_s: float, seed: int = 0,
            confidence: float = 0.9, resamples: int = 2000, fixed_s: float = 0.0) -> dict[str, Any]:
    """The whole input's calls, tokens, cost and wall time from ``items`` (the usages settled for
    ``sampled`` of ``population`` inputs): each figure's sum times ``population / sampled``, with a
    bootstrap interval (items drawn with replacement). Cost is ``None`` when no item has a price. Wall
    time scales ``wall_s``, the time the sample's inputs were in flight, and adds ``fixed_s`` (the
    start: Ray, models) once: an upper bound where the whole input keeps more in flight."""
    scale = population / max(sampled, 1)
    rng = random.Random(seed)
    draws = [[rng.randrange(len(items)) for _ in items] for _ in range(resamples)] if items else []
    low, high = (1 - confidence) / 2, (1 + confidence) / 2
    out: dict[str, Any] = {"inputs": population, "sampled": sampled, "confidence": confidence}
    for key in USAGE_KEYS:
        values = [item[key] for item in items]
        if key == "cost_usd" and all(v is None for v in values):
            out[key] = None
            continue
        values = [v or 0 for v in values]
        sums = sorted(sum(values[i] for i in draw) * scale for draw in draws) or [0.0]
        out[key] = {"projected": round(sum(values) * scale, 6), "low": round(sums[int(low * (len(sums) - 1))], 6),
                    "high": round(sums[int(high * (len(sums) - 1))], 6)}
    out["wall_time_s"] = round(wall_s * scale + fixed_s, 1)
    return out


def estimate_line(job: str, projected: dict[str, Any]) -> str:
    """The estimate's one printed line."""
    cost = projected["cost_usd"]
    money = "no priced model" if cost is None else f"${cost['projected']:.2f} (${cost['low']:.2f}-${cost['high']:.2f})"
    calls = projected["calls"]
    return (f"{job} estimate: {projected['inputs']} inputs from {projected['sampled']} sampled: "
            f"{calls['projected']:.0f} calls ({calls['low']:.0f}-{calls['high']:.0f}), "
            f"{projected['prompt_tokens']['projected'] + projected['completion_tokens']['projected']:.0f} tokens, "
            f"{money}, about {projected['wall_time_s']:.0f} s")
