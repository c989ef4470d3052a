"""Ask an engine many questions about images, paying only for the ones not asked before.

Judging a pair, scoring a plan with the rubric and generating a baseline plan are all the same
operation: render a prompt about one example's image, send it, parse the reply. :class:`Asker`
does that for a list of :class:`Query` objects:

- a query whose key is in the :class:`~selfrevision.evaluate.cache.RecordCache` costs no call;
- the same key asked twice in one run is sent once;
- misses go out in batches of ``batch_size`` (the engine parallelises inside a batch: the OpenAI
  engine keeps ``max_concurrency`` requests in flight, local engines batch on the GPU), each
  image decoded once per batch;
- a reply that does not parse is re-asked up to ``parse_retries`` times (sampling at the retry
  temperature, with a new seed, since a greedy judge would repeat itself), and the best attempt is
  kept and flagged ``ok=False`` when none parsed;
- every batch is written to the cache before the next one is sent, so a crash loses one batch.

Engine failures (the engine already retried the transport) are returned as errors and not
cached, so a rerun asks again. The engine is built only on the first miss: a fully cached rerun
needs neither the API key nor the model.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from PIL import Image

from selfrevision.engines import ChatRequest, Engine, SamplingParams, image_part, user_message
from selfrevision.evaluate.cache import RecordCache

log = logging.getLogger(__name__)

# A parser turns reply text into (values, ok); ``values`` must be JSON-serialisable.
Parser = Callable[[str], tuple[dict[str, Any], bool]]


@dataclass(frozen=True)
class Query:
    key: str
    text: str
    image_id: str | None = None
    system_prompt: str | None = None


@dataclass
class Answer:
    key: str
    values: dict[str, Any] = field(default_factory=dict)
    ok: bool = False
    attempts: int = 0
    reply: str = ""
    error: str | None = None
    cached: bool = False

    def record(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "values": json.dumps(self.values, ensure_ascii=False),
            "ok": self.ok,
            "attempts": self.attempts,
            "reply": self.reply,
        }

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> Answer:
        return cls(
            key=record["key"],
            values=json.loads(record["values"]),
            ok=bool(record["ok"]),
            attempts=int(record["attempts"]),
            reply=record.get("reply") or "",
            cached=True,
        )


def _known(values: dict[str, Any]) -> int:
    return sum(v is not None for v in values.values())


class Asker:
    """Cached, batched, parse-retried calls to one engine (see the module docstring)."""

    def __init__(
        self,
        engine_factory: Callable[[], Engine],
        cache: RecordCache,
        load_image: Callable[[str], Image.Image],
        sampling: SamplingParams,
        retry_sampling: SamplingParams | None = None,
        parse_retries: int = 0,
        batch_size: int = 64,
        image_last: bool = False,
    ):
        self._engine_factory = engine_factory
        self._engine: Engine | None = None
        self.cache = cache
        self.load_image = load_image
        self.sampling = sampling
        self.retry_sampling = retry_sampling or sampling
        self.parse_retries = parse_retries
        self.batch_size = batch_size
        # The image after the prompt text (the published judge's order) instead of before it.
        self.image_last = image_last
        self.calls = 0

    @property
    def engine(self) -> Engine:
        if self._engine is None:
            self._engine = self._engine_factory()
        return self._engine

    def close(self) -> None:
        if self._engine is not None:
            self._engine.close()
            self._engine = None

    def ask(self, queries: Sequence[Query], parse: Parser) -> dict[str, Answer]:
        answers: dict[str, Answer] = {}
        pending: dict[str, Query] = {}
        for query in queries:
            if query.key in answers or query.key in pending:
                continue
            record = self.cache.get(query.key)
            if record is not None:
                answers[query.key] = Answer.from_record(record)
            else:
                pending[query.key] = query
        todo = list(pending.values())
        for start in range(0, len(todo), self.batch_size):
            batch = self._ask_batch(todo[start : start + self.batch_size], parse)
            self.cache.put_many([a.record() for a in batch if a.error is None])
            answers.update((a.key, a) for a in batch)
            log.info("asked %d/%d new queries", min(start + self.batch_size, len(todo)), len(todo))
        return answers

    def _ask_batch(self, batch: list[Query], parse: Parser) -> list[Answer]:
        images = {q.image_id: self.load_image(q.image_id) for q in batch if q.image_id}
        answers = {q.key: Answer(q.key) for q in batch}
        todo = batch
        for attempt in range(1 + self.parse_retries):
            sampling = self.sampling if attempt == 0 else _reseeded(self.retry_sampling, attempt)
            requests = [ChatRequest(self._messages(q, images), sampling) for q in todo]
            self.calls += len(requests)
            generations = self.engine.generate(requests)
            retry = []
            for query, generation in zip(todo, generations, strict=True):
                answer = answers[query.key]
                answer.attempts += 1
                if generation.error is not None or generation.finish_reason == "error":
                    if not answer.reply:  # nothing to keep: report it, and ask again next run
                        answer.error = generation.error or "engine error"
                    continue
                values, ok = parse(generation.text)
                if ok or not answer.reply or _known(values) >= _known(answer.values):
                    answer.values, answer.reply, answer.ok = values, generation.text, ok
                if not ok:
                    retry.append(query)
            todo = retry
            if not todo:
                break
        return list(answers.values())

    def _messages(self, query: Query, images: dict[str, Image.Image]) -> list[dict[str, Any]]:
        parts: list[Any] = [image_part(images[query.image_id], key=query.image_id)] if query.image_id else []
        messages = [user_message(query.text, *parts) if self.image_last else user_message(*parts, query.text)]
        if query.system_prompt:
            messages.insert(0, {"role": "system", "content": query.system_prompt})
        return messages


def _reseeded(sampling: SamplingParams, attempt: int) -> SamplingParams:
    seed = (sampling.seed or 0) * 1000 + attempt
    return SamplingParams(sampling.temperature, sampling.top_p, sampling.max_tokens, seed)
