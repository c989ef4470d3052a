"""``suite=judge`` (the default): read the datasets, resolve every comparison's plans
(:mod:`selfrevision.evaluate.cells`), judge all pairs in one pass (so batches stay full and shared
pairs are asked once), aggregate, write the tables and files of :mod:`selfrevision.evaluate.records`.

Judging runs in the driver through the engine's own concurrency (the OpenAI engine keeps
``judge.model.openai.max_concurrency`` requests in flight; a local judge batches on the driver's
GPU) rather than as a Ray Data pipeline: an evaluation is hundreds to a few thousand calls, mostly
remote and cached, and the cache, the order-swapping and the per-comparison bookkeeping are
simplest in one process. So is the budget (``budget.max_cost_usd``): one in-process
:class:`~selfrevision.budget.Budget` admits each plan query of a generated or checkpoint source and
each judge query the cache does not answer; with
``estimate=true`` the suite runs on a seeded sample of the examples and that budget records the
queries' usage for the projection.
"""

from __future__ import annotations

import io
import json
from collections import Counter
from functools import partial
from typing import Any

import pandas as pd

from pipelines.evaluate import SuiteRun
from selfrevision.budget import Budget, sample_entry, sample_indices
from selfrevision.cost import total_cost
from selfrevision.engines.asker import Asker
from selfrevision.evaluate.aggregate import mean_score, win_rates
from selfrevision.evaluate.cache import record_caches
from selfrevision.evaluate.cells import Cell, PlanResolver, build_cells, dataset_configs
from selfrevision.evaluate.config import CheckpointSource, EvaluateConfig
from selfrevision.evaluate.judge import (
    CRITERIA,
    PairTask,
    PairVerdict,
    PairwiseJudge,
    RubricJudge,
    RubricTask,
    judge_asker,
    judge_meta,
)
from selfrevision.evaluate.records import (
    JUDGMENT_COLUMNS,
    JUDGMENTS_FILE,
    RATINGS_FILE,
    AbsoluteResult,
    ComparisonResult,
    as_ratings,
)
from selfrevision.evaluate.sources import EvalSet, ImageStore, PlanSet, load_evalset
from selfrevision.evaluate.tables import results_frame, write_tables
from selfrevision.io import write_bytes_atomic, write_text_atomic
from selfrevision.runtime import RunContext


def _bootstrap(cfg: EvaluateConfig) -> dict[str, Any]:
    """The settings of every bootstrap interval, as :func:`win_rates` and :func:`mean_score` take them."""
    return {"samples": cfg.bootstrap.samples, "confidence": cfg.bootstrap.confidence, "seed": cfg.seed}


def _judgment_rows(cell: Cell, verdicts: list[PairVerdict]) -> list[dict[str, Any]]:
    rows = []
    for key, verdict in zip(cell.keys, verdicts, strict=True):
        example = cell.evalset.examples[key]
        rows.append({
            "dataset": cell.evalset.name, "group": cell.group, "label": cell.label,
            "target": cell.comparison.target, "baseline": cell.comparison.baseline, "key": key,
            "image_path": example.image_path, "request": example.request,
            "target_plan": cell.target.plans[key], "baseline_plan": cell.baseline.plans[key],
            "identical": verdict.identical, **verdict.outcomes,
            "orders": json.dumps(verdict.orders, ensure_ascii=False),
        })
    return rows


def _absolute(judge: RubricJudge, cells: list[Cell], bootstrap: dict[str, Any]) -> list[AbsoluteResult]:
    """Rubric scores of every distinct plan source per dataset, on the examples it was compared on."""
    wanted: dict[tuple[str, str], tuple[EvalSet, PlanSet, set[str]]] = {}
    for cell in cells:
        for ref, plans in ((cell.comparison.target, cell.target), (cell.comparison.baseline, cell.baseline)):
            entry = wanted.setdefault((cell.evalset.name, ref), (cell.evalset, plans, set()))
            entry[2].update(cell.keys)
    results = []
    for (dataset, ref), (evalset, plans, keys) in wanted.items():
        ordered = [k for k in evalset.examples if k in keys]
        answers = judge.score([RubricTask(evalset.examples[k], plans.plans[k]) for k in ordered])
        scores = {c: [a.value.get(c) if a.error is None else None for a in answers] for c in CRITERIA}
        criteria = {c: mean_score(v, **bootstrap) for c, v in scores.items()}
        results.append(AbsoluteResult(dataset, plans.group, ref, plans.label, criteria))
    return results


def _comparisons(cfg: EvaluateConfig, cells: list[Cell], verdicts: list[PairVerdict]) -> list[ComparisonResult]:
    """One result per cell from its slice of ``verdicts`` (judged in the cells' order)."""
    rates = partial(win_rates, unparsed=cfg.unparsed, failed=cfg.failed, **_bootstrap(cfg))
    results, start = [], 0
    for cell in cells:
        mine = verdicts[start : start + len(cell.keys)]
        start += len(cell.keys)
        results.append(ComparisonResult(
            dataset=cell.evalset.name, group=cell.group, label=cell.label, target=cell.comparison.target,
            baseline=cell.comparison.baseline, n=len(cell.keys),
            criteria={c: rates([v.outcomes[c] for v in mine]) for c in CRITERIA},
            identical=sum(v.identical for v in mine), missing=len(cell.evalset.examples) - len(cell.keys),
            extra_calls=cell.extra_calls(),
        ))
    return results


def _write_judgments(cfg: EvaluateConfig, ctx: RunContext, cells: list[Cell], verdicts: list[PairVerdict]) -> None:
    """``judgments.parquet`` (one row per judged pair) and the same verdicts as ``ratings.csv``."""
    rows, start = [], 0
    for cell in cells:
        rows += _judgment_rows(cell, verdicts[start : start + len(cell.keys)])
        start += len(cell.keys)
    frame = pd.DataFrame(rows, columns=JUDGMENT_COLUMNS)
    buffer = io.BytesIO()
    frame.to_parquet(buffer, index=False)
    write_bytes_atomic(ctx.path(JUDGMENTS_FILE), buffer.getvalue())
    rater = f"{cfg.judge.judge_id}/{cfg.run_name}"
    write_text_atomic(ctx.path(RATINGS_FILE), as_ratings(frame, rater).to_csv(index=False))


def _judge(cfg: EvaluateConfig, cells: list[Cell], asker: Asker) -> tuple[list[PairVerdict], list[AbsoluteResult]]:
    """Every cell's pairs judged in one pass (and with ``absolute`` every plan source scored)."""
    try:
        tasks = [PairTask(c.evalset.examples[k], c.target.plans[k], c.baseline.plans[k]) for c in cells for k in c.keys]
        verdicts = PairwiseJudge.from_config(asker, cfg.judge, cfg.seed).judge(tasks)
        absolute = _absolute(RubricJudge.from_config(asker, cfg.judge), cells, _bootstrap(cfg)) if cfg.absolute else []
    finally:
        asker.close()
    return verdicts, absolute


def _sample_examples(cfg: EvaluateConfig, evalsets: dict[str, EvalSet]) -> tuple[int, int]:
    """``estimate=true``: keep ``estimate.sample`` examples of all datasets, drawn with ``seed``, before any
    plan is generated or judged; returns (examples, kept)."""
    keys = [(name, key) for name, evalset in evalsets.items() for key in evalset.examples]
    kept = {keys[i] for i in sample_indices(len(keys), cfg.estimate.sample, cfg.seed)}
    for name, evalset in evalsets.items():
        evalset.examples = {k: e for k, e in evalset.examples.items() if (name, k) in kept}
    return len(keys), len(kept)


def _spending(cfg: EvaluateConfig, budget: Budget, sampled: tuple[int, int]) -> dict[str, Any]:
    """The summary's ``budget`` (with a cap) and ``estimate`` (the sample's recorded queries) entries."""
    state = budget.snapshot()
    out: dict[str, Any] = {"budget": state} if cfg.budget.max_cost_usd is not None else {}
    return {**out, "estimate": sample_entry(state, "examples", *sampled)} if cfg.estimate.enabled else out


def run_judge_suite(cfg: EvaluateConfig, ctx: RunContext) -> SuiteRun:
    images = ImageStore()
    evalsets = {d.name: load_evalset(d, images) for d in dataset_configs(cfg)}
    sampled = _sample_examples(cfg, evalsets) if cfg.estimate.enabled else (0, 0)
    caches = record_caches(cfg.cache, cfg.output_dir, "judgments", "plans")
    budget = Budget(None if cfg.estimate.enabled else cfg.budget.max_cost_usd, record=cfg.estimate.enabled)
    resolver = PlanResolver(cfg, caches["plans"], budget)
    cells = build_cells(cfg, evalsets, resolver)
    asker = judge_asker(cfg.judge, caches["judgments"], images)
    asker.budget = budget
    verdicts, absolute = _judge(cfg, cells, asker)
    results = _comparisons(cfg, cells, verdicts)
    meta = judge_meta(cfg.judge) | {"unparsed_policy": cfg.unparsed, "failed_policy": cfg.failed, "seed": cfg.seed,
                                    "bootstrap": cfg.bootstrap.model_dump()}
    written = write_tables(ctx.run_dir, results, absolute, meta, cfg.chart)
    _write_judgments(cfg, ctx, cells, verdicts)
    counts = Counter(o for v in verdicts for o in v.outcomes.values())
    summary = {
        "suite": "judge",
        "datasets": {n: {"examples": len(e.examples), "skipped": dict(e.skipped)} for n, e in evalsets.items()},
        "comparisons": len(results), "pairs": len(verdicts), "identical_pairs": sum(v.identical for v in verdicts),
        "judge_calls": asker.calls, "judge_reasks": asker.reasks, "cache_hits": caches["judgments"].hits,
        # this run's priced calls: the judge's and the generated plan sources'
        "cost_usd": total_cost([asker.cost_usd, *(p.cost_usd for p in resolver.resolved.values() if p)]),
        "judge_cost_usd": asker.cost_usd,
        "unparsed": counts["unparsed"], "errors": counts["error"],
        # examples a source has no plan for (failed distill rows, failed generations)
        "plan_errors": {f"{d}/{r}": p.errors for (r, d), p in resolver.resolved.items() if p and p.errors},
        "outputs": [*written, JUDGMENTS_FILE, RATINGS_FILE],
        "overall_imp": {f"{r.dataset}/{r.group}/{r.label}": r.criteria["Overall"].imp for r in results},
        **_spending(cfg, budget, sampled),
    }
    tracked = ({k: summary[k] for k in ("pairs", "judge_calls", "unparsed", "errors", "cost_usd")
                if summary[k] is not None}
               | {f"imp/{k}": v for k, v in summary["overall_imp"].items()})
    judged = {cfg.sources[ref].model.path for c in cells for ref in (c.comparison.target, c.comparison.baseline)
              if isinstance(cfg.sources.get(ref), CheckpointSource)}
    return SuiteRun(summary, {"results": results_frame(results)}, tracked, sorted(judged))
