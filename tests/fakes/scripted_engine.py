"""A scripted test double of :class:`~selfrevision.engines.Engine` for loop and judge tests.

It records every call and answers from a script, so a test can pin exact call sequences::

    engine = ScriptedEngine({
        "initial_plan": "<plan>1. Go</plan>",          # always this reply
        "critique": ["<critic>a</critic>", ""],          # consumed in order, one per call
        "verify": lambda call: "yes" if "Go fast" in call.prompt else "no",
    })
    ...
    assert engine.prompt_names == ["initial_plan", "critique", ...]
    assert [len(b) for b in engine.batches] == [3, 3, ...]

``replies`` is a callable ``(ScriptedCall) -> str | Generation`` or a mapping from prompt name
(the template that rendered the prompt, recognised by its fixed opening text) to a string, a list
(one item per call; running out is a test failure) or such a callable. ``scores`` does the same
for ``score_choices`` with ``dict[str, float]`` log-probabilities (or a ``ChoiceScores``).
Token counts are whitespace word counts. ``ScriptedEngine.error(msg)`` is a failed generation.
:class:`DelayedScriptedEngine` answers its awaited calls after a scripted delay, for the async runner.
"""

from __future__ import annotations

import asyncio
import string
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from selfrevision.engines.base import ChatRequest, ChoiceScores, Engine, Generation, SamplingParams, images_in
from selfrevision.prompts import PROMPTS


def _opening(text: str) -> str:
    """A template's literal text before its first field."""
    literal, _, _, _ = next(iter(string.Formatter().parse(text)), ("", None, None, None))
    return literal


_OPENINGS = sorted(((_opening(t.text), t.name) for t in PROMPTS.values()), key=lambda x: -len(x[0]))


def prompt_name(prompt: str) -> str | None:
    """The name of the template whose fixed opening ``prompt`` starts with (longest wins)."""
    return next((name for opening, name in _OPENINGS if opening and prompt.startswith(opening)), None)


@dataclass
class ScriptedCall:
    kind: Literal["generate", "score"]
    prompt: str
    prompt_name: str | None
    sampling: SamplingParams
    messages: list[dict[str, Any]]
    batch: int
    choices: tuple[str, ...] = ()

    @property
    def image_keys(self) -> list[str]:
        return [part["key"] for part in images_in(self.messages)]


Script = Callable[[ScriptedCall], Any] | Mapping[str, Any]


@dataclass
class ScriptedEngine(Engine):
    replies: Script = field(default_factory=dict)
    scores: Script = field(default_factory=dict)
    calls: list[ScriptedCall] = field(default_factory=list)
    batches: list[list[ScriptedCall]] = field(default_factory=list)
    name: str = "scripted"

    @staticmethod
    def error(message: str = "scripted failure") -> Generation:
        return Generation("", 0, 0, finish_reason="error", error=message)

    @property
    def prompt_names(self) -> list[str | None]:
        return [c.prompt_name for c in self.calls]

    def _record(self, requests: Sequence[ChatRequest], kind, choices=()) -> list[ScriptedCall]:
        batch = []
        for request in requests:
            user = [m for m in request.messages if m["role"] == "user"][-1]
            content = user["content"]
            text = content if isinstance(content, str) else "\n".join(
                p["text"] for p in content if p.get("type") == "text")
            batch.append(ScriptedCall(kind, text, prompt_name(text), request.sampling, request.messages,
                                      len(self.batches), tuple(choices)))
        self.calls.extend(batch)
        self.batches.append(batch)
        return batch

    @staticmethod
    def _answer(script: Script, call: ScriptedCall):
        if callable(script):
            return script(call)
        if call.prompt_name not in script:
            raise AssertionError(f"no scripted reply for prompt {call.prompt_name!r}: {call.prompt[:80]!r}")
        entry = script[call.prompt_name]
        if isinstance(entry, list):
            if not entry:
                raise AssertionError(f"scripted replies for {call.prompt_name!r} ran out")
            return entry.pop(0)
        return entry(call) if callable(entry) else entry

    def _generation(self, call: ScriptedCall) -> Generation:
        reply = self._answer(self.replies, call)
        return reply if isinstance(reply, Generation) else Generation(reply, len(call.prompt.split()),
                                                                       len(reply.split()))

    def _scores(self, call: ScriptedCall) -> ChoiceScores:
        reply = self._answer(self.scores, call)
        return reply if isinstance(reply, ChoiceScores) else ChoiceScores(dict(reply), len(call.prompt.split()))

    def generate(self, requests: Sequence[ChatRequest]) -> list[Generation]:
        return [self._generation(call) for call in self._record(requests, "generate")]

    def score_choices(self, requests: Sequence[ChatRequest], choices: Sequence[str]) -> list[ChoiceScores]:
        return [self._scores(call) for call in self._record(requests, "score", choices)]


@dataclass
class DelayedScriptedEngine(ScriptedEngine):
    """A :class:`ScriptedEngine` for the async runner: each awaited call is recorded at once (a
    batch of one), waits ``delay(call)`` seconds on the caller's event loop, then answers from the
    script. ``max_in_flight`` is the most calls outstanding at once, ``max_examples_in_flight``
    the most distinct images (one per example) among them; ``spans`` holds each call's
    ``(call, start, end)`` in ``time.perf_counter()`` seconds."""

    delay: Callable[[ScriptedCall], float] = lambda call: 0.0
    spans: list[tuple[ScriptedCall, float, float]] = field(default_factory=list)
    max_in_flight: int = 0
    max_examples_in_flight: int = 0
    _outstanding: list[ScriptedCall] = field(default_factory=list)

    async def _wait(self, call: ScriptedCall) -> None:
        start = time.perf_counter()
        self._outstanding.append(call)
        self.max_in_flight = max(self.max_in_flight, len(self._outstanding))
        examples = {tuple(c.image_keys) for c in self._outstanding}
        self.max_examples_in_flight = max(self.max_examples_in_flight, len(examples))
        try:
            await asyncio.sleep(self.delay(call))
        finally:
            self._outstanding.remove(call)
            self.spans.append((call, start, time.perf_counter()))

    async def generate_async(self, request: ChatRequest) -> Generation:
        (call,) = self._record([request], "generate")
        await self._wait(call)
        return self._generation(call)

    async def score_choices_async(self, request: ChatRequest, choices: Sequence[str]) -> ChoiceScores:
        (call,) = self._record([request], "score", choices)
        await self._wait(call)
        return self._scores(call)
