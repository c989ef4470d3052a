"""The evaluate job's suites; :data:`SUITES` maps ``suite=`` to the function that runs it.

``judge`` (default): read the datasets, resolve every comparison's plans, judge all pairs in one
pass (so batches stay full and shared pairs are asked once), aggregate, write the tables.
``agreement``: rater agreement between human annotation files and judge runs.
``embodied``: the block world (``pipelines.embodied_suite``). ``traces``: HAMSTER paths for the
steps of plans on real scenes, rated per step (``selfrevision.evaluate.traces``).

Judging runs in the driver through the engine's own concurrency (the OpenAI engine keeps
``judge.max_concurrency`` requests in flight; a local judge batches on the driver's GPU) rather
than as a Ray Data pipeline: an evaluation is hundreds to a few thousand calls, mostly remote and
cached, and the cache, the order-swapping and the per-comparison bookkeeping are simplest in one
process. A new suite is one function ``(EvaluateConfig, RunContext) -> summary dict`` added here.
"""

from __future__ import annotations

import io
import json
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from selfrevision.config.errors import ConfigError
from selfrevision.engines import SamplingParams, build_engine
from selfrevision.evaluate.aggregate import mean_score, win_rates
from selfrevision.evaluate.agreement import agreement_report, load_raters, markdown_agreement
from selfrevision.evaluate.cache import RecordCache
from selfrevision.evaluate.calls import Asker
from selfrevision.evaluate.config import ComparisonConfig, DatasetConfig, DistillSource, EvaluateConfig
from selfrevision.evaluate.judge import (
    CRITERIA,
    PairTask,
    PairVerdict,
    PairwiseJudge,
    RubricJudge,
    RubricTask,
)
from selfrevision.evaluate.sources import (
    EvalSet,
    ImageStore,
    PlanSet,
    distill_plans,
    generated_plans,
    load_evalset,
    parse_source_ref,
)
from selfrevision.evaluate.tables import AbsoluteResult, ComparisonResult, results_frame, write_tables
from selfrevision.io import write_bytes_atomic, write_json_atomic, write_text_atomic
from selfrevision.prompts import get_prompt
from selfrevision.runtime import RunContext
from selfrevision.tracking import Tracker

log = logging.getLogger(__name__)


@dataclass
class Cell:
    """One comparison on one dataset, with the examples both sides have plans for."""

    comparison: ComparisonConfig
    evalset: EvalSet
    target: PlanSet
    baseline: PlanSet
    keys: list[str]

    @property
    def group(self) -> str:
        return self.comparison.group or self.baseline.group

    @property
    def label(self) -> str:
        return self.comparison.label or self.target.label

    def extra_calls(self) -> float | None:
        """+#Inf: the target's extra calls per example minus the baseline's, when both are known."""
        if not self.keys or not all(
            k in self.target.extra_calls and k in self.baseline.extra_calls for k in self.keys
        ):
            return None
        diffs = [self.target.extra_calls[k] - self.baseline.extra_calls[k] for k in self.keys]
        return round(sum(diffs) / len(diffs), 2)


def dataset_configs(cfg: EvaluateConfig) -> list[DatasetConfig]:
    """``datasets``, or the one dataset the top-level ``input`` / ``image_root`` / ``limit`` name."""
    if cfg.datasets:
        return [
            d if d.limit or not cfg.limit else d.model_copy(update={"limit": cfg.limit}) for d in cfg.datasets
        ]
    if not cfg.input:
        raise ConfigError(
            "nothing to evaluate: set input=<distill run dir or pairs file>, or declare datasets"
        )
    path = Path(cfg.input.rstrip("/"))
    name = (path.stem if path.suffix in (".csv", ".parquet") else path.name) or "dataset"
    return [DatasetConfig(name=name, input=cfg.input, image_root=cfg.image_root, limit=cfg.limit)]


def default_comparisons(evalsets: list[EvalSet]) -> list[ComparisonConfig]:
    """Each distill model's final plan against its own p0 (one row per strategy it ran)."""
    found: dict[tuple[str, str], ComparisonConfig] = {}
    for evalset in evalsets:
        for model, frame in evalset.models().items():
            strategies = sorted(frame["strategy"].dropna().unique()) if "strategy" in frame else []
            suffixes = [f"@{s}" for s in strategies if s != "p0"] if len(strategies) > 1 else [""]
            if strategies == ["p0"]:
                continue  # a p0-only run: its final plan is its p0
            for suffix in suffixes:
                target, baseline = f"{model}:final_plan{suffix}", f"{model}:p0{suffix}"
                found.setdefault((target, baseline), ComparisonConfig(target=target, baseline=baseline))
    return list(found.values())


class PlanResolver:
    """Resolves source references per dataset, once each."""

    def __init__(self, cfg: EvaluateConfig, cache: RecordCache):
        self.cfg = cfg
        self.cache = cache
        # (source reference, dataset) -> its plans; None where the source does not exist
        self.resolved: dict[tuple[str, str], PlanSet | None] = {}

    def generates(self, ref: str) -> bool:
        """Whether resolving ``ref`` calls a model (a generated or checkpoint source)."""
        return not isinstance(parse_source_ref(ref, self.cfg.sources), DistillSource)

    def get(self, ref: str, evalset: EvalSet) -> PlanSet | None:
        if (ref, evalset.name) not in self.resolved:
            source = parse_source_ref(ref, self.cfg.sources)
            if isinstance(source, DistillSource):
                plans = distill_plans(source, evalset)
            else:
                plans = generated_plans(source, ref, evalset, self.cache, source.model.batch_size)
            self.resolved[(ref, evalset.name)] = plans
        return self.resolved[(ref, evalset.name)]


def build_cells(cfg: EvaluateConfig, evalsets: dict[str, EvalSet], resolver: PlanResolver) -> list[Cell]:
    comparisons = cfg.comparisons or default_comparisons(list(evalsets.values()))
    if not comparisons:
        raise ConfigError("no comparisons: the inputs hold no distill models to compare; declare comparisons")
    cells, seen = [], set()
    for comparison in comparisons:
        for name in comparison.datasets or evalsets:
            if name not in evalsets:
                raise ConfigError(
                    f"comparison {comparison.target} vs {comparison.baseline}: unknown dataset "
                    f"{name!r} (datasets: {sorted(evalsets)})"
                )
            evalset = evalsets[name]
            # Distill references first: they are free, and where one does not apply no plan is generated.
            plans: dict[str, PlanSet | None] = {}
            for ref in sorted((comparison.target, comparison.baseline), key=resolver.generates):
                plans[ref] = resolver.get(ref, evalset)
                if plans[ref] is None:
                    break
            target, baseline = plans.get(comparison.target), plans.get(comparison.baseline)
            if target is None or baseline is None:
                if comparison.datasets:
                    raise ConfigError(
                        f"comparison {comparison.target} vs {comparison.baseline}: dataset {name!r} "
                        "has no such distill model"
                    )
                log.info(
                    "comparison %s vs %s does not apply to %s", comparison.target, comparison.baseline, name
                )
                continue
            keys = [k for k in evalset.examples if k in target.plans and k in baseline.plans]
            cell = Cell(comparison, evalset, target, baseline, keys)
            if (name, cell.group, cell.label) in seen:
                raise ConfigError(
                    f"two comparisons share the row {cell.group} ⇔ {cell.label} on {name}: give "
                    "them distinct labels (comparisons.N.label)"
                )
            seen.add((name, cell.group, cell.label))
            cells.append(cell)
    if not cells:
        raise ConfigError("no comparison applies to any dataset (are the distill model names right?)")
    return cells


def _judge_asker(cfg: EvaluateConfig, cache: RecordCache, images: ImageStore) -> Asker:
    judge = cfg.judge
    # A judge at the API's default temperature (null) samples: it gets a seed like any sampled one.
    seed = judge.replicate if judge.temperature is None or judge.temperature > 0 else None
    return Asker(
        lambda: build_engine(judge.engine_config()),
        cache,
        images.load,
        SamplingParams(temperature=judge.temperature, max_tokens=judge.max_tokens, seed=seed),
        retry_sampling=SamplingParams(
            temperature=max(judge.retry_temperature, judge.temperature or 0.0),
            max_tokens=judge.max_tokens,
            seed=judge.replicate,
        ),
        parse_retries=judge.parse_retries,
        batch_size=judge.batch_size,
        image_last=judge.image_position == "last",
    )


JUDGMENT_COLUMNS = [
    "dataset",
    "group",
    "label",
    "target",
    "baseline",
    "key",
    "image_path",
    "request",
    "target_plan",
    "baseline_plan",
    "identical",
    *CRITERIA,
    "orders",
]


def _judgment_rows(cell: Cell, verdicts: list[PairVerdict]) -> list[dict[str, Any]]:
    rows = []
    for key, verdict in zip(cell.keys, verdicts, strict=True):
        example = cell.evalset.examples[key]
        rows.append(
            {
                "dataset": cell.evalset.name,
                "group": cell.group,
                "label": cell.label,
                "target": cell.comparison.target,
                "baseline": cell.comparison.baseline,
                "key": key,
                "image_path": example.image_path,
                "request": example.request,
                "target_plan": cell.target.plans[key],
                "baseline_plan": cell.baseline.plans[key],
                "identical": verdict.identical,
                **verdict.outcomes,
                "orders": json.dumps(verdict.orders, ensure_ascii=False),
            }
        )
    return rows


def _ratings(rows: pd.DataFrame, rater: str) -> pd.DataFrame:
    """The judgments in the rater CSV format of :mod:`selfrevision.evaluate.agreement`."""
    ratings = rows[["key", "dataset", "group", "label", "target", "baseline", *CRITERIA]].rename(
        columns={"key": "item_id"}
    )
    for criterion in CRITERIA:
        ratings[criterion] = ratings[criterion].where(
            ratings[criterion].isin(["target", "baseline", "tie"]), ""
        )
    return ratings.assign(rater=rater)


def _absolute(cfg: EvaluateConfig, cells: list[Cell], asker: Asker) -> list[AbsoluteResult]:
    """Rubric scores of every distinct plan source per dataset, on the examples it was compared on."""
    judge = RubricJudge(
        asker,
        get_prompt(cfg.judge.rubric_prompt),
        cfg.judge.judge_id,
        cfg.judge.temperature,
        cfg.judge.replicate,
    )
    wanted: dict[tuple[str, str], tuple[EvalSet, PlanSet, set[str]]] = {}
    for cell in cells:
        for ref, plans in ((cell.comparison.target, cell.target), (cell.comparison.baseline, cell.baseline)):
            entry = wanted.setdefault((cell.evalset.name, ref), (cell.evalset, plans, set()))
            entry[2].update(cell.keys)
    results = []
    for (dataset, ref), (evalset, plans, keys) in wanted.items():
        ordered = [k for k in evalset.examples if k in keys]
        answers = judge.score([RubricTask(evalset.examples[k], plans.plans[k]) for k in ordered])
        scores = {c: [a.values.get(c) if a.error is None else None for a in answers] for c in CRITERIA}
        results.append(
            AbsoluteResult(
                dataset,
                plans.group,
                ref,
                plans.label,
                {
                    c: mean_score(v, cfg.bootstrap.samples, cfg.bootstrap.confidence, cfg.seed)
                    for c, v in scores.items()
                },
            )
        )
    return results


def _track(
    cfg: EvaluateConfig, ctx: RunContext, tables: dict[str, pd.DataFrame], summary: dict[str, Any]
) -> None:
    tracker = Tracker(cfg.wandb, ctx.run_dir, cfg.run_name, cfg.model_dump(mode="json"), job_type="evaluate")
    try:
        for key, frame in tables.items():
            clean = frame.astype(object).where(frame.notna(), None)
            tracker.log_table(key, list(clean.columns), clean.values.tolist())
        tracker.summary(summary)
    finally:
        tracker.finish()


def run_judge_suite(cfg: EvaluateConfig, ctx: RunContext) -> dict[str, Any]:
    images = ImageStore()
    evalsets = {d.name: load_evalset(d, images) for d in dataset_configs(cfg)}
    cache_root = cfg.cache.dir or str(Path(cfg.output_dir) / "evaluate-cache")
    judgments = RecordCache(f"{cache_root}/judgments" if cfg.cache.enabled else None)
    plans = RecordCache(f"{cache_root}/plans" if cfg.cache.enabled else None)
    resolver = PlanResolver(cfg, plans)
    cells = build_cells(cfg, evalsets, resolver)

    asker = _judge_asker(cfg, judgments, images)
    judge = PairwiseJudge(
        asker,
        get_prompt(cfg.judge.prompt),
        cfg.judge.judge_id,
        cfg.judge.orders,
        cfg.seed,
        cfg.judge.temperature,
        cfg.judge.replicate,
        cfg.judge.parsing,
    )
    try:
        tasks = [
            PairTask(c.evalset.examples[k], c.target.plans[k], c.baseline.plans[k])
            for c in cells
            for k in c.keys
        ]
        verdicts = judge.judge(tasks)
        absolute = _absolute(cfg, cells, asker) if cfg.absolute else []
    finally:
        asker.close()

    results, rows, start = [], [], 0
    for cell in cells:
        mine = verdicts[start : start + len(cell.keys)]
        start += len(cell.keys)
        rows += _judgment_rows(cell, mine)
        criteria = {
            c: win_rates(
                [v.outcomes[c] for v in mine],
                cfg.unparsed,
                cfg.bootstrap.samples,
                cfg.bootstrap.confidence,
                cfg.seed,
            )
            for c in CRITERIA
        }
        results.append(
            ComparisonResult(
                dataset=cell.evalset.name,
                group=cell.group,
                label=cell.label,
                target=cell.comparison.target,
                baseline=cell.comparison.baseline,
                n=len(cell.keys),
                criteria=criteria,
                identical=sum(v.identical for v in mine),
                missing=len(cell.evalset.examples) - len(cell.keys),
                extra_calls=cell.extra_calls(),
            )
        )

    meta = {
        "judge": cfg.judge.judge_id,
        "judge_engine": cfg.judge.engine,
        "prompt": get_prompt(cfg.judge.prompt).id,
        "orders": cfg.judge.orders,
        "unparsed_policy": cfg.unparsed,
        "seed": cfg.seed,
        "bootstrap": cfg.bootstrap.model_dump(),
    }
    written = write_tables(ctx.run_dir, results, absolute, meta, cfg.chart)
    frame = pd.DataFrame(rows, columns=JUDGMENT_COLUMNS)
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    write_bytes_atomic(ctx.path("judgments.parquet"), buffer.getvalue())
    rater = f"{cfg.judge.judge_id}/{cfg.run_name}"
    write_text_atomic(ctx.path("ratings.csv"), _ratings(frame, rater).to_csv(index=False))

    counts = Counter(o for v in verdicts for o in v.outcomes.values())
    summary = {
        "suite": "judge",
        "datasets": {
            n: {"examples": len(e.examples), "skipped": dict(e.skipped)} for n, e in evalsets.items()
        },
        "comparisons": len(results),
        "pairs": len(tasks),
        "identical_pairs": sum(v.identical for v in verdicts),
        "judge_calls": asker.calls,
        "cache_hits": judgments.hits,
        "unparsed": counts["unparsed"],
        "errors": counts["error"],
        # examples a source has no plan for (failed distill rows, failed generations)
        "plan_errors": {f"{d}/{r}": p.errors for (r, d), p in resolver.resolved.items() if p and p.errors},
        "outputs": [*written, "judgments.parquet", "ratings.csv"],
        "overall_imp": {f"{r.dataset}/{r.group}/{r.label}": r.criteria["Overall"].imp for r in results},
    }
    tables = {"results": results_frame(results)}
    _track(
        cfg,
        ctx,
        tables,
        {k: summary[k] for k in ("pairs", "judge_calls", "unparsed", "errors")}
        | {f"imp/{k}": v for k, v in summary["overall_imp"].items()},
    )
    return summary


def run_agreement_suite(cfg: EvaluateConfig, ctx: RunContext) -> dict[str, Any]:
    spec = cfg.agreement
    raters = [r for path in spec.human for r in load_raters(path, "human")]
    raters += [r for path in spec.model for r in load_raters(path, "model", spec.dataset, spec.comparison)]
    if len(raters) < 2:
        raise ConfigError(
            "agreement needs at least two raters: set agreement.human=[...] and/or agreement.model=[...]"
        )
    report = agreement_report(raters, spec.categories)
    write_json_atomic(ctx.path("agreement.json"), report)
    rows = [
        {"criterion": c, "pair_type": t, **v}
        for c, values in report["criteria"].items()
        for t, v in values["pair_types"].items()
    ]
    frame = pd.DataFrame(rows)
    write_text_atomic(ctx.path("agreement.csv"), frame.to_csv(index=False))
    write_text_atomic(ctx.path("agreement.md"), markdown_agreement(report))
    _track(cfg, ctx, {"agreement": frame}, {"raters": len(raters)})
    return {
        "suite": "agreement",
        "raters": len(raters),
        "outputs": ["agreement.json", "agreement.csv", "agreement.md"],
    }


def run_embodied_suite(cfg: EvaluateConfig, ctx: RunContext) -> dict[str, Any]:
    """The block world on Ray (imported here: the simulator and Ray load only for this suite)."""
    from pipelines.embodied_suite import run_embodied_suite as run

    return run(cfg, ctx)


def run_traces_suite(cfg: EvaluateConfig, ctx: RunContext) -> dict[str, Any]:
    """The real-scene path-trace study (imported here: it builds on this module's plan sources)."""
    from selfrevision.evaluate.traces import run_traces_suite as run

    return run(cfg, ctx)


SUITES: dict[str, Callable[[EvaluateConfig, RunContext], dict[str, Any]]] = {
    "judge": run_judge_suite,
    "agreement": run_agreement_suite,
    "embodied": run_embodied_suite,
    "traces": run_traces_suite,
}


def run_evaluation(cfg: EvaluateConfig, ctx: RunContext) -> dict[str, Any]:
    return SUITES[cfg.suite](cfg, ctx)
