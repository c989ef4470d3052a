"""The prepare pipeline's model stage: one replica of one model, asking the filter and/or the goals.

Where :mod:`pipelines.prepare` places the stage (one pool per model, the steps it serves), this is
what a replica does with an image: ask with the step's sampling and retries, note what each call
cost in the row, and let the reply decide the row (kept with its goals, filtered with its reasons,
or an error); the row's decision is final, so the next step and the driver only read it.

With a budget (:func:`selfrevision.budget.shared_budget`, one actor for every pool), the first model
stage admits each image before its first call and settles what its calls cost; a refused image stays
pending (its reasons say ``budget_exhausted``, which a later stage passes by) and the driver does not write
it, so a rerun with a larger budget decides it. A later stage charges its calls to the budget.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import pyarrow as pa
import ray
from PIL import Image

from pipelines.actor_pool import EngineFactory
from selfrevision.budget import BUDGET_EXHAUSTED, SharedBudget, usage
from selfrevision.config.schema import ModelConfig, Pricing
from selfrevision.cost import batched, pricing_of
from selfrevision.engines import Engine, SamplingParams, build_engine, gather_or_cancel
from selfrevision.engines.asker import Answer, Asker, Query
from selfrevision.engines.base import Guided
from selfrevision.engines.rate_limit import replica_share
from selfrevision.prepare.checks import open_model_image
from selfrevision.prepare.config import CallConfig, FilterConfig, GoalsConfig
from selfrevision.prepare.filter import READERS
from selfrevision.prepare.goals import goal_pair_id, parse_goals
from selfrevision.prepare.records import ERROR, FILTERED, KEPT, PENDING, decide, to_table
from selfrevision.prompts import ParseResult, PromptTemplate, get_prompt
from selfrevision.prompts.schemas import filter_schema, goals_schema


def stage_asker(engine: Engine, cfg: CallConfig, seed: int, pricing: Pricing | None = None,
                **batch: str | None) -> Asker:
    """How a model stage asks about an image: ``cfg``'s sampling, retries, seeding and image
    position, each answer priced at the model's ``pricing``; a failed request is asked again too,
    since here it would decide the image's row.
    ``batch``: the asker's ``batch_stage`` and ``batch_folder`` for a model in ``openai.mode: batch``,
    whose replica's images of a batch then go as one Batch API job (recorded in the run folder)."""
    return Asker(engine, SamplingParams(cfg.temperature, cfg.top_p, cfg.max_tokens), retries=cfg.retries,
                 retry_temperature=cfg.retry_temperature, seed=seed if cfg.send_seed else None,
                 retry_errors=True, image_last=cfg.image_position == "last", pricing=pricing, **batch)


class ModelStage:
    """One replica of one model, running the steps it serves (``filter``, ``goals`` or both)."""

    def __init__(
        self,
        model: dict,
        steps: list[str],
        filter_cfg: dict,
        goals_cfg: dict,
        seed: int,
        engine_factory: EngineFactory | None = None,
        budget: SharedBudget | None = None,
        admits: bool = True,
        batch_folder: str | None = None,
    ) -> None:
        self.model = ModelConfig.model_validate(model)
        self.steps = steps
        self.filter = FilterConfig.model_validate(filter_cfg)
        self.goals = GoalsConfig.model_validate(goals_cfg)
        self.filter_prompt = get_prompt(self.filter.prompt)
        self.goal_prompt = get_prompt(self.goals.prompt)
        self.engine = (engine_factory or build_engine)(replica_share(self.model))  # its share of the rate limits
        self.askers = {step: stage_asker(self.engine, getattr(self, step), seed, pricing_of(self.model), **(
            {"batch_stage": f"{self.model.name}-{step}", "batch_folder": batch_folder} if batched(self.model) else {}))
            for step in ("filter", "goals")}
        # structured: true -> a step's replies are constrained to the JSON its parser reads
        schemas = {"filter": filter_schema(self.filter_prompt.render(), self.filter.keep_if),
                   "goals": goals_schema(self.goals.requests_per_image)}
        self.guided = {step: Guided(step, json_schema=schema) if getattr(self, step).structured else None
                       for step, schema in schemas.items()}
        self.node_id = ray.get_runtime_context().get_node_id()
        self.budget, self.admits = budget, admits  # admits: the first model stage, where an image starts

    async def __call__(self, batch: pa.Table) -> pa.Table:
        rows = batch.to_pylist()
        await gather_or_cancel(self.spend(row) for row in rows
                               if row["status"] == PENDING and BUDGET_EXHAUSTED not in row["reasons"])
        return to_table(rows)

    async def spend(self, row: dict) -> None:
        """:meth:`process` within the budget: admitted first (the first stage), its calls settled or charged."""
        if self.budget is None:
            return await self.process(row)
        if self.admits and not await self.budget.admit():
            row["reasons"] = [*row["reasons"], BUDGET_EXHAUSTED]
            return
        # The image that prices the rest goes synchronously (see Asker._within_budget).
        sync = self.admits and batched(self.model) and await self.budget.pricing()
        answers = await self.process(row, sync)
        costs = [a.cost_usd for a in answers if a.cost_usd is not None]  # each at its own (batch or sync) price
        used = usage(sum(a.attempts for a in answers), sum(a.prompt_tokens for a in answers),
                     sum(a.completion_tokens for a in answers), sum(costs) if costs else None)
        await (self.budget.settle if self.admits else self.budget.charge)(used)

    async def process(self, row: dict, sync: bool = False) -> list[Answer]:
        """Run this model's steps on one pending image (decoded once for all of them); ``sync``: every call
        on the engine's per-request path, even in Batch API mode. The steps' answers."""
        image = open_model_image(row["model_image"])
        answers = []
        if "filter" in self.steps:
            answers.append(await self.run_filter(row, image, sync))
        if "goals" in self.steps and row["status"] == PENDING:
            answers.append(await self.run_goals(row, image, sync))
        return answers

    async def _ask(self, row: dict, image: Image.Image, stage: str, prefix: str, prompt: PromptTemplate,
                   parse: Callable[[str], ParseResult], sync: bool) -> Answer:
        """Ask about ``row``'s image for ``stage`` and note what it cost in the row's ``<prefix>_*`` columns.
        The image goes with its encoded bytes, which an engine sending images as stored sends."""
        query = Query(f"{stage}/{row['image_id']}", prompt.render(), row["image_id"], image,
                      image_data=row["model_image"], guided=self.guided[stage])
        outcome = await self.askers[stage].answer(query, parse, sync)
        row.update({
            f"{prefix}_reply": outcome.reply,
            f"{prefix}_attempts": outcome.attempts,
            f"{prefix}_prompt_tokens": outcome.prompt_tokens,
            f"{prefix}_completion_tokens": outcome.completion_tokens,
            f"{prefix}_model": self.model.name,
            f"{prefix}_prompt": prompt.id,
            "node_id": self.node_id,
        })
        return outcome

    async def run_filter(self, row: dict, image: Image.Image, sync: bool = False) -> Answer:
        keep_if = self.filter.keep_if
        parse, keep = READERS[self.filter.parsing]
        outcome = await self._ask(row, image, "filter", "filter", self.filter_prompt,
                                  lambda text: parse(text, keep_if), sync)
        verdict = outcome.value if isinstance(outcome.value, dict) else None
        row["filter_verdict"] = json.dumps(verdict) if verdict is not None else None
        if outcome.error:
            decide(row, ERROR, "filter", ["engine_error"], outcome.error)
        elif outcome.ok:
            decision = keep(verdict, keep_if)
            if not decision.keep:
                decide(row, FILTERED, "filter", decision.reasons)
        elif self.filter.on_invalid == "error":
            decide(row, ERROR, "filter", ["filter_invalid_reply"], outcome.parse_error)
        elif self.filter.on_invalid == "filter":
            decide(row, FILTERED, "filter", ["filter_invalid_reply"])
        else:  # keep: on to goal generation, with the reason noted
            row["reasons"] = [*row["reasons"], "filter_invalid_reply"]
        return outcome

    async def run_goals(self, row: dict, image: Image.Image, sync: bool = False) -> Answer:
        n = self.goals.requests_per_image
        outcome = await self._ask(row, image, "goals", "goal", self.goal_prompt, lambda text: parse_goals(text, n),
                                  sync)
        if outcome.ok:
            row["goals"] = [
                {
                    "index": g.index,
                    "pair_id": goal_pair_id(row["image_id"], self.goal_prompt.id, g.index),
                    "request": g.request,
                    "reference_plan": g.reference_plan,
                    "robot_response": g.robot_response,
                }
                for g in outcome.value
            ]
            row["n_pairs"] = len(row["goals"])
            decide(row, KEPT, "goals", row["reasons"])
        else:
            reason = "engine_error" if outcome.error else "goals_invalid_reply"
            decide(row, ERROR, "goals", [reason], outcome.error or outcome.parse_error)
        return outcome
