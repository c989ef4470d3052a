"""What goes in and what comes out of the loop: examples, per-call trace steps, results.

The trace keeps every call an example made, in order, with its raw output and how it was read,
so any result can be audited ("why was this revision accepted?") and any analysis of the loop
(acceptance rates per round, verify position bias, token cost per stage) can run on the output
files alone (the totals over results are :mod:`selfrevision.distill.stats`). Prompts are not
stored: each is its template (``prompt_id``) filled with the plans of the steps named in
``inputs``, so storing them would only multiply the output size.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

from PIL import Image

# The stages that write the base plan a method's extra calls are counted against.
BASE_STAGES = ("initial_plan", "fewshot_plan")


def count_extra_calls(stages) -> int:
    """Calls beyond the base plan, from the stages of a trace (see :attr:`LoopResult.extra_calls`)."""
    return sum(stage not in BASE_STAGES for stage in stages)


@dataclass
class LoopExample:
    """One planning problem: an image (or none, for text-only engines) and the user's request."""

    example_id: str
    image: Image.Image | None
    request: str
    # The objects a block-study prompt lists ("red block, blue block, and green block"); only
    # templates with an ``{items}`` field use it.
    items: str | None = None


@dataclass
class TraceStep:
    """One model call of one example."""

    index: int
    stage: str
    kind: Literal["generate", "score"]
    prompt_id: str
    round: int = 0
    attempt: int | None = None
    # Trace indices of the steps whose plans/critique the prompt was built from.
    inputs: list[int] = field(default_factory=list)
    temperature: float = 0.0
    top_p: float = 1.0
    max_tokens: int = 0
    seed: int | None = None
    output: str | None = None
    finish_reason: str | None = None
    parse_method: str | None = None
    parse_ok: bool | None = None
    # Verify steps: does the reply say Plan 2 is better; logprob mode adds log p(yes) - log p(no).
    verdict: bool | None = None
    margin: float | None = None
    prompt_tokens: int = 0
    completion_tokens: int = 0
    # A machine-readable remark, one of :mod:`selfrevision.distill.flags` (raw_fallback, empty_critique, ...).
    flag: str | None = None
    # The sampling knobs the engine ran a generate call with once its defaults (a local engine's
    # local.generation_defaults) filled what the request left unset: temperature (0 = greedy), top_p,
    # top_k (0 = off), repetition_penalty, and any other knob in effect. Null where the engine cannot
    # know them (a remote server) and for score calls.
    sampling: dict[str, Any] | None = None


@dataclass
class LoopResult:
    """The outcome of one example; :meth:`to_row` flattens it for a parquet table."""

    example_id: str
    strategy: str
    request: str
    p0: str | None
    final_plan: str | None
    improved: bool
    rounds: int
    trace: list[TraceStep]
    wall_time_s: float
    engine_time_s: float
    p0_parsed: bool | None = None
    final_parsed: bool | None = None
    error: str | None = None
    # This example's share of the time its replica's engine had a call in flight: each moment is
    # shared equally by the examples awaiting the engine then, so the shares add up to the busy time.
    engine_busy_s: float = 0.0

    @classmethod
    def failure(cls, example_id: str, request: str, strategy: str, reason: str) -> LoopResult:
        """An example that never reached the loop (an unreadable image, an empty request): no calls."""
        return cls(example_id=example_id, strategy=strategy, request=request, p0=None, final_plan=None,
                   improved=False, rounds=0, trace=[], wall_time_s=0.0, engine_time_s=0.0, error=reason)

    @property
    def n_calls(self) -> int:
        return len(self.trace)

    @property
    def extra_calls(self) -> int:
        """The paper's +#Inf: every call beyond the base plan (the zero- or few-shot p0 and its
        retries; the published code did not count p0 tries either). best-of-N has no base plan:
        its N samples and the selection are all extra (5 + 1 = 6)."""
        return count_extra_calls(s.stage for s in self.trace)

    @property
    def prompt_tokens(self) -> int:
        return sum(s.prompt_tokens for s in self.trace)

    @property
    def completion_tokens(self) -> int:
        return sum(s.completion_tokens for s in self.trace)

    @property
    def flags(self) -> dict[str, int]:
        return dict(sorted(Counter(s.flag for s in self.trace if s.flag).items()))

    @property
    def stages(self) -> list[str]:
        return [s.stage for s in self.trace]

    def to_row(self) -> dict[str, Any]:
        return {
            "example_id": self.example_id,
            "strategy": self.strategy,
            "request": self.request,
            "p0": self.p0,
            "final_plan": self.final_plan,
            "improved": self.improved,
            "rounds": self.rounds,
            "n_calls": self.n_calls,
            "prompt_tokens": self.prompt_tokens,
            "completion_tokens": self.completion_tokens,
            "wall_time_s": self.wall_time_s,
            "engine_time_s": self.engine_time_s,
            "engine_busy_s": self.engine_busy_s,
            "p0_parsed": self.p0_parsed,
            "final_parsed": self.final_parsed,
            "flags": json.dumps(self.flags),
            # vars(): a step's fields in declaration order (its __init__ sets them in that order), as
            # asdict gives them but without its deep copy, the larger part of a row's cost.
            "trace": json.dumps([vars(s) for s in self.trace], ensure_ascii=False),
            "error": self.error,
        }
