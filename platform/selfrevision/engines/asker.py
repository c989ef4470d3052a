"""Asking a model a question about an image: call, parse, re-ask what did not parse, count, cache.

Every model call outside the distill loop is this one operation: prepare's quality filter and goal
generation, evaluate's judge, rubric, generated plans, path model and rater, the embodied suite's
coder and path predictor. A :class:`Query` is a rendered prompt (callers render a registered
template: :func:`selfrevision.prompts.get_prompt`), optionally an image (first in the user turn, or
last; with its stored bytes where the caller has them, for an engine that sends them as they are)
and a system turn; :class:`Asker` answers it, on the call core every model call stands on
(:mod:`selfrevision.engines.calls`: messages, seeds, lazy engine, parse-and-retry):

- each query is its own coroutine on the engine's per-request path
  (:meth:`~selfrevision.engines.Engine.generate_async`): the engine batches the awaits that arrive
  together or keeps its request lanes busy, and a query's retry goes out as soon as its own reply is
  in, never after a batch's slowest reply. :meth:`Asker.ask_async` runs at most ``concurrency``
  queries at once (that many worker coroutines take the next query when one finishes), so a
  160K-query stage holds ``concurrency`` tasks, not 160K;
- a reply that does not parse is asked again, up to ``retries`` times, at ``retry_temperature`` with
  a fresh seed (a greedy model asked the same question again repeats itself). The answer keeps the
  latest attempt that ranks at least as high as the one kept before (``rank``; by default every
  attempt ranks the same, so the last one is kept; :func:`known_values` keeps the reply with the
  most fields read, evaluate's rule). A parsed attempt ends the query;
- a request the engine failed (its transport retries spent) never replaces a reply; it ends the
  query unless ``retry_errors`` (prepare, where the failure decides the image's row; evaluate asks a
  failed query again in the next run instead). An answer without any reply carries the error;
- attempts and prompt/completion tokens are counted per answer, calls (and re-asks) per asker;
- with a model in ``openai.mode: batch`` (a ``batch_stage``) the first attempts of the queries
  asked together (all of :meth:`Asker.ask_async`'s, a prepare replica's concurrent
  :meth:`Asker.answer` calls) are gathered into one Batch API job
  (:class:`~selfrevision.engines.openai_batch.BatchGatherer`: half the price, recorded in
  ``batch_folder`` so a rerun reuses it), and the re-asks of replies that did not parse go
  synchronously or, with ``openai.batch_retries: batch``, into the next batch; parsing, ranking
  and counting are the same;
- with a ``cache`` (:class:`Cache`, e.g. evaluate's ``RecordCache``) a cached key costs no call, the
  same key asked twice in one run is sent once, and answers are stored every ``flush_every``
  replies, so a crash loses at most that many; failed requests are not stored, so a rerun asks
  again. The engine is built on the first miss: a fully cached rerun needs no model or API key.

Seeds: an attempt is :func:`~selfrevision.engines.calls.seeded` by the asker's seed, the query's
key and the attempt, so a reply never depends on which queries ran beside it (greedy attempts, and
every attempt of an asker whose seed is ``None``, carry none).
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

from PIL import Image

from selfrevision.budget import BUDGET_EXHAUSTED, Admission, usage
from selfrevision.config.schema import ModelConfig, Pricing
from selfrevision.cost import batched, cost_usd, pricing_of
from selfrevision.engines.base import ChatRequest, Engine, Generation, Guided, SamplingParams, gather_or_cancel
from selfrevision.engines.calls import LazyEngine, ParseRetry, chat_messages, seeded
from selfrevision.engines.lru import LRU
from selfrevision.engines.openai_batch import BatchGatherer, BatchRunner
from selfrevision.engines.registry import build_engine
from selfrevision.prompts import ParseResult

log = logging.getLogger(__name__)

Parser = Callable[[str], ParseResult]
Rank = Callable[[ParseResult], float]


def as_text(text: str) -> ParseResult:
    """A parser for replies taken as they are (generated plans, code, paths parsed later)."""
    return ParseResult(text, True, "text")


def known_values(parsed: ParseResult) -> float:
    """Rank of a reply whose value is a dict of fields: how many of them it gave (not ``None``)."""
    values = parsed.value if isinstance(parsed.value, dict) else {}
    return sum(v is not None for v in values.values())


class Cache(Protocol):
    """Where answers are kept between runs: records (flat dicts with a ``key``) by key."""

    def get(self, key: str) -> dict[str, Any] | None: ...

    def put_many(self, records: list[dict[str, Any]]) -> None: ...


@dataclass(frozen=True)
class Query:
    """One question: ``key`` names it (cache, dedup, seeds), ``text`` is the rendered prompt.

    The image is ``image`` when the caller holds it decoded already, else the asker loads
    ``image_id`` (which also keys the engines' image preprocessing); ``image_data`` are its bytes
    as stored, where the caller holds them. ``guided`` constrains the reply (structured outputs);
    the parser still reads it."""

    key: str
    text: str
    image_id: str | None = None
    image: Image.Image | None = None
    system_prompt: str | None = None
    image_data: bytes | None = None
    guided: Guided | None = None


@dataclass
class Answer:
    """The kept attempt's reply and parse, and what all attempts together cost."""

    key: str
    value: Any = None
    ok: bool = False
    attempts: int = 0
    reply: str = ""
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cached_prompt_tokens: int = 0  # of prompt_tokens, those the server's prompt cache served (billed lower)
    cost_usd: float | None = None  # what the attempts cost at the asker's price (a batch's at the batch price)
    error: str | None = None  # the engine's error, when no attempt got a reply
    parse_error: str | None = None  # why the kept reply did not parse
    cached: bool = False

    def record(self) -> dict[str, Any]:
        """The cache record (the column names evaluate's caches have always used)."""
        return {
            "key": self.key,
            "values": json.dumps(self.value, ensure_ascii=False),
            "ok": self.ok,
            "attempts": self.attempts,
            "reply": self.reply,
        }

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> Answer:
        return cls(
            key=record["key"],
            value=json.loads(record["values"]),
            ok=bool(record["ok"]),
            attempts=int(record["attempts"]),
            reply=record.get("reply") or "",
            cached=True,
        )


@dataclass
class _Asking:
    """One query being answered: its answer so far and the attempts still to make."""

    query: Query
    answer: Answer
    tries: ParseRetry[ParseResult]

    def __post_init__(self) -> None:
        self.attempts = iter(self.tries)

    def next_attempt(self) -> int | None:
        return next(self.attempts, None)


class Asker:
    """Per-query, parse-retried, optionally cached calls to one engine (see the module docstring).

    ``engine`` is an :class:`Engine` (the caller owns it) or a factory called on the first miss
    (the asker owns what it built: :meth:`close`). ``load_image`` turns a query's ``image_id`` into
    its picture and ``load_image_data``, if given, into its stored bytes; the loaded ones are kept
    for the queries in flight beside it (``2 * concurrency`` of them). With ``batch_stage`` (an
    :class:`~selfrevision.engines.openai_engine.OpenAIEngine` only) the queries go in Batch API
    jobs, recorded under ``batch_folder`` (none: not recorded, a rerun submits again).
    """

    def __init__(
        self,
        engine: Engine | Callable[[], Engine],
        sampling: SamplingParams,
        *,
        retries: int = 0,
        retry_temperature: float | None = None,
        seed: int | None = 0,
        rank: Rank | None = None,
        retry_errors: bool = False,
        cache: Cache | None = None,
        load_image: Callable[[str], Image.Image] | None = None,
        load_image_data: Callable[[str], bytes] | None = None,
        image_last: bool = False,
        concurrency: int = 64,
        flush_every: int = 64,
        batch_stage: str | None = None,
        batch_folder: str | None = None,
        pricing: Pricing | None = None,
    ) -> None:
        self._engine = LazyEngine(engine)
        self.sampling = sampling
        self.retry_sampling = replace(
            sampling, temperature=sampling.temperature if retry_temperature is None else retry_temperature
        )
        self.retries = retries
        self.seed = seed
        self.rank = rank
        self.retry_errors = retry_errors
        self.cache = cache
        self.load_image = load_image
        self.load_image_data = load_image_data
        self.image_last = image_last  # the image after the prompt text (the published judge's order)
        self.concurrency = concurrency
        self.flush_every = flush_every
        self.calls = 0
        self.reasks = 0  # of those calls, the re-asks (a reply that did not parse, a failed request retried)
        # The tokens of the calls this asker made (cached answers cost nothing), priced at ``pricing``
        # (:meth:`for_model` passes the model's price, if it has one).
        self.usage = {"prompt_tokens": 0, "completion_tokens": 0, "cached_prompt_tokens": 0}
        self.batch_usage = dict.fromkeys(self.usage, 0)  # of the calls a batch answered (the batch price)
        self.batch_stage, self.batch_folder = batch_stage, batch_folder
        self._gatherer: BatchGatherer | None = None
        self.pricing = pricing
        # A spending cap (selfrevision.budget.Budget) admitting each uncached query of the per-query
        # path: a refused one is answered with the error BUDGET_EXHAUSTED (never cached: a rerun asks it).
        self.budget: Admission | None = None
        self._images: LRU[str, tuple[Image.Image, bytes | None]] = LRU(2 * concurrency)

    @classmethod
    def for_model(cls, model: ModelConfig, sampling: SamplingParams, **options: Any) -> Asker:
        """An asker for a configured model: its engine built on the first uncached query, and as
        many queries in flight (and answers per cache flush) as the model's ``batch_size``; the
        ``batch_stage`` and ``batch_folder`` options apply to a model in ``openai.mode: batch`` only."""
        defaults = {"concurrency": model.batch_size, "flush_every": model.batch_size, "pricing": pricing_of(model)}
        if not batched(model):
            options = {k: v for k, v in options.items() if k not in ("batch_stage", "batch_folder")}
        return cls(lambda: build_engine(model), sampling, **(defaults | options))

    @property
    def engine(self) -> Engine:
        return self._engine.get()

    @property
    def cost_usd(self) -> float | None:
        """What this asker's calls cost at its model's price (a batch's at the batch price); ``None`` without one."""
        sync = cost_usd(self.pricing, **self.usage)
        return None if sync is None else sync + cost_usd(self.pricing, **self.batch_usage, batch=True)

    def close(self) -> None:
        """Close the engine if this asker built it (and forget the batch runner that used it)."""
        self._engine.close()
        self._gatherer = None

    def ask(self, queries: Sequence[Query], parse: Parser) -> dict[str, Answer]:
        """:meth:`ask_async` for code without a running event loop (it would block that loop)."""
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return asyncio.run(self.ask_async(queries, parse))
        raise RuntimeError("Asker.ask was called inside a running event loop; await Asker.ask_async there")

    async def ask_async(self, queries: Sequence[Query], parse: Parser) -> dict[str, Answer]:
        """Every query's answer by key: cached ones at once, the rest ``concurrency`` at a time."""
        answers: dict[str, Answer] = {}
        todo: list[Query] = []
        for query in queries:
            if query.key in answers:
                continue
            record = self.cache.get(query.key) if self.cache is not None else None
            if record is not None:
                answers[query.key] = Answer.from_record(record)
            else:
                answers[query.key] = Answer(query.key)  # a placeholder: the same key is sent once
                todo.append(query)
        fresh: list[dict[str, Any]] = []
        pending = iter(todo)
        done = 0

        async def worker() -> None:
            nonlocal done
            for query in pending:
                answer = await self._within_budget(query, parse)
                answers[query.key] = answer
                done += 1
                if answer.error is None and self.cache is not None:
                    fresh.append(answer.record())
                    if len(fresh) >= self.flush_every:
                        self._flush(fresh)
                        log.info("asked %d/%d new queries", done, len(todo))

        try:  # if one worker raises, the others stop before the final flush: none asks on unseen
            # a model in batch mode: every query in flight at once, so their first attempts make one batch
            workers = len(todo) if self.batch_stage is not None else min(self.concurrency, len(todo))
            await gather_or_cancel(worker() for _ in range(workers))
        finally:
            self._flush(fresh)
        return answers

    def _flush(self, records: list[dict[str, Any]]) -> None:
        if records:
            self.cache.put_many(list(records))
            records.clear()

    async def _within_budget(self, query: Query, parse: Parser) -> Answer:
        """:meth:`answer`, admitted by :attr:`budget` first and settled with what its attempts cost."""
        if self.budget is None:
            return await self.answer(query, parse)
        if not await self.budget.admit():
            return Answer(query.key, error=BUDGET_EXHAUSTED)
        # The input that prices the rest goes synchronously: in a batch of its own it would hold every
        # other query back for a whole batch round (up to 24 h).
        answer = await self.answer(query, parse, sync=self.batch_stage is not None and await self.budget.pricing())
        await self.budget.settle(usage(answer.attempts, answer.prompt_tokens, answer.completion_tokens,
                                       answer.cost_usd))
        return answer

    async def answer(self, query: Query, parse: Parser, sync: bool = False) -> Answer:
        """One query's answer, re-asked while its reply does not parse (no cache); ``sync``: on the
        engine's per-request path even for a model in batch mode."""
        asking = self._asking(query)
        return await self._ask_on(asking, asking.next_attempt(), parse, sync)

    def _asking(self, query: Query) -> _Asking:
        return _Asking(query, Answer(query.key), ParseRetry(self.retries, self.rank))

    def _request(self, query: Query, attempt: int, messages: list[dict[str, Any]] | None = None) -> ChatRequest:
        messages = self._messages(query) if messages is None else messages
        return ChatRequest(messages, self._sampling(query.key, attempt), query.guided)

    async def _ask_on(self, asking: _Asking, attempt: int | None, parse: Parser, sync: bool = False) -> Answer:
        """Make ``attempt`` and the query's further attempts, one at a time on the engine's per-request
        path, or, for a model in batch mode, gathered into a batch with the requests asked beside it."""
        messages = self._messages(asking.query) if attempt is not None else []
        while attempt is not None:
            request = self._request(asking.query, attempt, messages)
            gatherer = None if sync else self._batch_gatherer(attempt)
            if gatherer is None:
                generation, batch = await self.engine.generate_async(request), False
            else:
                reply = await gatherer.ask(f"{asking.query.key}#{attempt}", request)
                generation, batch = reply.generation, reply.batched
            if not self._take(asking, attempt, generation, parse, batch):
                break
            attempt = asking.next_attempt()
        return asking.answer

    def _batch_gatherer(self, attempt: int) -> BatchGatherer | None:
        """Where a batch-mode attempt goes: a first attempt, and a re-ask under ``batch_retries: batch``."""
        if self.batch_stage is None:
            return None
        if self._gatherer is None:
            settings = self.engine.settings
            self._gatherer = BatchGatherer(BatchRunner(self.engine, self.batch_folder, self.batch_stage),
                                           settings.batch_collect_s)
        return self._gatherer if attempt == 0 or self._gatherer.runner.settings.batch_retries == "batch" else None

    def _take(self, asking: _Asking, attempt: int, generation: Generation, parse: Parser, batch: bool = False) -> bool:
        """Count one attempt's reply and keep it if it ranks; whether the query may be asked again."""
        answer, tries = asking.answer, asking.tries
        self.calls += 1
        self.reasks += attempt > 0
        usage = self.batch_usage if batch else self.usage
        usage["prompt_tokens"] += generation.prompt_tokens
        usage["completion_tokens"] += generation.completion_tokens
        usage["cached_prompt_tokens"] += generation.cached_prompt_tokens
        answer.attempts += 1
        answer.prompt_tokens += generation.prompt_tokens
        answer.completion_tokens += generation.completion_tokens
        answer.cached_prompt_tokens += generation.cached_prompt_tokens
        price = cost_usd(self.pricing, generation.prompt_tokens, generation.completion_tokens,
                         generation.cached_prompt_tokens, batch)
        if price is not None:
            answer.cost_usd = (answer.cost_usd or 0.0) + price
        if generation.finish_reason == "error" or generation.error is not None:
            if tries.kept is None:
                answer.error = generation.error or "engine error"
            return self.retry_errors
        parsed = parse(generation.text)
        if tries.offer(parsed, parsed.ok):
            answer.value, answer.ok, answer.reply = parsed.value, parsed.ok, generation.text
            answer.parse_error, answer.error = parsed.error, None
        return True

    def _sampling(self, key: str, attempt: int) -> SamplingParams:
        return seeded(self.sampling if attempt == 0 else self.retry_sampling, self.seed, key, attempt)

    def _image(self, query: Query) -> tuple[Image.Image | None, bytes | None]:
        """The query's picture and stored bytes, loaded (once for the queries in flight) by its ``image_id``."""
        if query.image is not None or query.image_id is None:
            return query.image, query.image_data
        return self._images.get(query.image_id, lambda: self._load(query.image_id))

    def _load(self, image_id: str) -> tuple[Image.Image, bytes | None]:
        data = self.load_image_data(image_id) if self.load_image_data is not None else None
        return self.load_image(image_id), data

    def _messages(self, query: Query) -> list[dict[str, Any]]:
        image, data = self._image(query)
        return chat_messages(query.text, image, key=query.image_id, data=data, image_last=self.image_last,
                             system=query.system_prompt)
