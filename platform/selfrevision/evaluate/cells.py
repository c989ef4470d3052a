"""The judge suite's table cells: which comparison applies to which dataset, with which plans.

A comparison (``comparisons``, or by default each distill model's final plan against its own p0)
becomes one :class:`Cell` per dataset it applies to; :class:`PlanResolver` resolves each plan
source once per dataset (distill columns are free, generated and checkpoint plans call a model,
so they are resolved only where the other side exists). The path-trace study resolves its plan
sources the same way.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from selfrevision.budget import Admission
from selfrevision.errors import ConfigError
from selfrevision.evaluate.cache import RecordCache
from selfrevision.evaluate.config import ComparisonConfig, DatasetConfig, DistillSource, EvaluateConfig
from selfrevision.evaluate.sources import EvalSet, PlanSet, distill_plans, generated_plans, parse_source_ref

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

    def __init__(self, cfg: EvaluateConfig, cache: RecordCache, budget: Admission | None = None):
        self.cfg = cfg
        self.cache = cache
        self.budget = budget  # the job's spending cap, shared with the judge: it admits each plan query too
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
                plans = generated_plans(source, ref, evalset, self.cache, self.budget)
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
