"""Ask a model about one image, parse the reply, and ask again only if it did not parse.

Both model stages (filter, goals) need the same thing for each image: one call, then, while the
reply does not parse (or the request failed), another, up to ``retries`` times. Each image is its
own coroutine on the engine's per-request path (:meth:`~selfrevision.engines.Engine.generate_async`),
so a stage awaits all its images at once: the engine batches them or keeps its request lanes
busy, and an image's retry goes out as soon as its own reply is in, not after the whole batch's.
Retries sample at the retry temperature with a fresh seed, because asking a greedy model the same
question again returns the same unusable text. What each image cost (attempts, tokens) is kept
with its outcome so the job can account per stage.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

from PIL import Image

from selfrevision.engines import ChatRequest, Engine, SamplingParams, image_part, user_message
from selfrevision.prepare.config import CallConfig
from selfrevision.prompts import ParseResult


@dataclass
class CallOutcome:
    """The last attempt's reply and parse, plus what all attempts together cost."""

    parsed: ParseResult
    reply: str
    attempts: int
    prompt_tokens: int
    completion_tokens: int
    engine_error: str | None = None

    @property
    def ok(self) -> bool:
        return self.parsed.ok


def call_seed(seed: int, image_id: str, stage: str, attempt: int) -> int:
    """A per-call seed: reruns reproduce replies wherever the engine honours seeds."""
    digest = hashlib.blake2b(f"{seed}\x00{image_id}\x00{stage}\x00{attempt}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "big") & 0x7FFFFFFF


async def ask(
    engine: Engine,
    image_id: str,
    image: Image.Image,
    prompt: str,
    cfg: CallConfig,
    parse: Callable[[str], ParseResult],
    seed: int,
    stage: str,
) -> CallOutcome:
    """The outcome of asking about ``image`` (keyed ``image_id``): the image and ``prompt`` as one
    user turn, re-asked while the reply does not parse."""
    prompt_tokens = completion_tokens = 0
    for attempt in range(cfg.retries + 1):
        request = ChatRequest(
            [user_message(image_part(image, key=image_id), prompt)],
            SamplingParams(
                temperature=cfg.temperature if attempt == 0 else cfg.retry_temperature,
                top_p=cfg.top_p,
                max_tokens=cfg.max_tokens,
                seed=call_seed(seed, image_id, stage, attempt),
            ),
        )
        generation = await engine.generate_async(request)
        prompt_tokens += generation.prompt_tokens
        completion_tokens += generation.completion_tokens
        engine_error = (generation.error or "request failed") if generation.finish_reason == "error" else None
        parsed = ParseResult(None, False, "engine_error", engine_error) if engine_error else parse(generation.text)
        outcome = CallOutcome(parsed, generation.text, attempt + 1, prompt_tokens, completion_tokens, engine_error)
        if parsed.ok:
            break
    return outcome
