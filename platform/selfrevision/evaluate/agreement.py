"""Judge reliability: how well raters (humans, judge runs) agree, per criterion.

The paper's appendix compares three human annotators and three GPT-4o runs (temperature 0.6) on
30 pairs with the Brennan-Prediger coefficient, averaged over human-human, model-model and
human-model rater pairs, and reports how often all three humans agreed. Brennan-Prediger corrects
observed agreement for chance with a uniform chance rate 1/q over q categories,
``BP = (p_o - 1/q) / (1 - 1/q)``, so it is not inflated or deflated by a rater's label mix the
way Cohen's kappa (``(p_o - p_e) / (1 - p_e)`` with ``p_e`` from both raters' label shares) is;
both are reported.

Rater CSV format (one or more raters per file; extra columns are ignored)::

    item_id,rater,Coverage,Ordering,Completeness,Image-Grounded,Overall,plan_a
    9f2c...,alice,A,B,Tie,A,A,target

- ``item_id``: the example being compared; a judge run's ``ratings.csv`` uses the example key
  of its ``judgments.parquet``, so annotation sheets made from that file line up with it.
- ``rater``: optional (default: the file's name).
- the five criteria (headers matched loosely: ``Image Grounded`` works): ``A`` / ``B`` / ``Tie``
  (any case, "Plan A"...) or ``target`` / ``baseline`` / ``tie``; empty = not rated.
- ``plan_a``: optional, ``target`` or ``baseline``: which plan this rater saw as Plan A. With it,
  A/B labels become target/baseline, so raters shown different orders are compared correctly;
  without it, A/B labels are compared as written (every rater must have seen the same order).

A judge run directory may be given instead of a file: its ``ratings.csv`` (filtered to one
dataset / comparison when it holds several) is one model rater.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from selfrevision.errors import ConfigError
from selfrevision.evaluate.judge import CRITERIA, criterion_of, normalize_label
from selfrevision.evaluate.records import RATINGS_FILE
from selfrevision.stats import brennan_prediger, cohen_kappa, full_consensus, observed_agreement

PAIR_TYPES = ("human-human", "model-model", "human-model")
_SIDES = {"target": "target", "baseline": "baseline", "tie": "tie"}


@dataclass
class Rater:
    name: str
    kind: str  # human | model
    # criterion -> item_id -> label
    labels: dict[str, dict[str, str]] = field(default_factory=dict)
    frame: str = "sides"  # "sides": target/baseline/tie; "positions": A/B/Tie as shown


def _label(value: Any, plan_a: Any) -> tuple[str | None, str | None]:
    """(label, frame) of one cell."""
    if value is None or (isinstance(value, float) and pd.isna(value)) or not str(value).strip():
        return None, None
    text = str(value).strip().lower()
    if text in _SIDES:
        return _SIDES[text], "sides"
    position = normalize_label(str(value))
    if position is None:
        return "?", None
    side = str(plan_a).strip().lower() if isinstance(plan_a, str) else ""
    if side in ("target", "baseline"):
        other = "baseline" if side == "target" else "target"
        return {"A": side, "B": other, "Tie": "tie"}[position], "sides"
    return position, "positions"


def raters_from_frame(frame: pd.DataFrame, kind: str, default_name: str, origin: str) -> list[Rater]:
    if "item_id" not in frame:
        raise ConfigError(f"{origin}: a rater CSV needs an item_id column (found {list(frame.columns)})")
    columns = {criterion_of(str(c)): c for c in frame.columns if criterion_of(str(c))}
    missing = [c for c in CRITERIA if c not in columns]
    if missing:
        raise ConfigError(f"{origin}: rater CSV lacks the criteria columns {missing}")
    names = (
        frame["rater"].fillna(default_name).astype(str)
        if "rater" in frame
        else pd.Series(default_name, index=frame.index)
    )
    raters = []
    for name, rows in frame.groupby(names, sort=False):
        rater = Rater(str(name), kind, {c: {} for c in CRITERIA})
        frames = set()
        for row in rows.to_dict("records"):
            for criterion, column in columns.items():
                label, label_frame = _label(row[column], row.get("plan_a"))
                if label == "?":
                    raise ConfigError(
                        f"{origin}: rater {name!r}, item {row['item_id']!r}: cannot read "
                        f"{criterion} label {row[column]!r} (use A, B, Tie, target, baseline)"
                    )
                if label is not None:
                    rater.labels[criterion][str(row["item_id"])] = label
                    frames.add(label_frame)
        if len(frames) > 1:
            raise ConfigError(f"{origin}: rater {name!r} mixes A/B labels without plan_a and target/baseline")
        rater.frame = frames.pop() if frames else "sides"
        raters.append(rater)
    return raters


def load_raters(
    spec: str, kind: str, dataset: str | None = None, comparison: str | None = None
) -> list[Rater]:
    """Raters of a CSV file, or the one model rater of a judge run directory."""
    path = Path(spec)
    if path.is_dir():
        ratings = path / RATINGS_FILE
        if not ratings.is_file():
            raise ConfigError(f"{spec!r}: not a judge run directory (no {RATINGS_FILE})")
        frame = pd.read_csv(ratings, dtype=str, keep_default_na=False)
        if dataset is not None:
            frame = frame[frame["dataset"] == dataset]
        if comparison is not None:
            frame = frame[(frame["label"] == comparison) | (frame["target"] == comparison)]
        combos = frame[["dataset", "group", "label"]].drop_duplicates()
        if len(combos) != 1:
            raise ConfigError(
                f"{ratings}: {len(combos)} dataset/comparison combinations match; choose one with "
                f"agreement.dataset= and agreement.comparison= (found "
                f"{combos.to_dict('records')})"
            )
        return raters_from_frame(frame.assign(rater=path.name), kind, path.name, str(ratings))
    if not path.is_file():
        raise ConfigError(f"rater file {spec!r} does not exist")
    return raters_from_frame(pd.read_csv(path, dtype=str, keep_default_na=False), kind, path.stem, spec)


def _mean(values: list[float | None]) -> float | None:
    defined = [v for v in values if v is not None]
    return round(sum(defined) / len(defined), 4) if defined else None


def agreement_report(raters: list[Rater], categories: int = 3) -> dict[str, Any]:
    """Mean BP and kappa per criterion and pair type, full consensus per rater kind, and every pair."""
    frames = {r.frame for r in raters}
    if len(frames) > 1:
        raise ConfigError(
            "some raters give target/baseline labels (or A/B with plan_a) and others bare A/B: "
            "add a plan_a column to the bare A/B files"
        )
    names = [r.name for r in raters]
    if len(set(names)) != len(names):
        raise ConfigError(f"duplicate rater names {sorted({n for n in names if names.count(n) > 1})}")
    report: dict[str, Any] = {
        "raters": [{"name": r.name, "kind": r.kind} for r in raters],
        "categories": categories,
        "criteria": {},
        "pairs": [],
    }
    for criterion in CRITERIA:
        per_type: dict[str, dict[str, list]] = {t: {"bp": [], "kappa": [], "items": []} for t in PAIR_TYPES}
        for a, b in itertools.combinations(raters, 2):
            kind = "human-model" if a.kind != b.kind else f"{a.kind}-{a.kind}"
            x, y = a.labels[criterion], b.labels[criterion]
            bp, kappa = brennan_prediger(x, y, categories), cohen_kappa(x, y)
            p_o, items = observed_agreement(x, y)
            per_type[kind]["bp"].append(bp)
            per_type[kind]["kappa"].append(kappa)
            per_type[kind]["items"].append(items)
            report["pairs"].append(
                {
                    "criterion": criterion,
                    "pair_type": kind,
                    "raters": [a.name, b.name],
                    "items": items,
                    "observed": p_o,
                    "bp": bp,
                    "kappa": kappa,
                }
            )
        consensus = {}
        for group in ("human", "model", "all"):
            members = [r.labels[criterion] for r in raters if group == "all" or r.kind == group]
            share, items = full_consensus(members) if len(members) >= 2 else (None, 0)
            consensus[group] = {"share": share, "items": items, "raters": len(members)}
        report["criteria"][criterion] = {
            "pair_types": {
                t: {
                    "bp": _mean(v["bp"]),
                    "kappa": _mean(v["kappa"]),
                    "pairs": len(v["bp"]),
                    "items": _mean(v["items"]),
                }
                for t, v in per_type.items()
            },
            "full_consensus": consensus,
        }
    return report


def markdown_agreement(report: dict[str, Any]) -> str:
    def fmt(value):
        return "–" if value is None else f"{value:.3f}"

    titles = {"bp": "Brennan-Prediger coefficient", "kappa": "Cohen's kappa"}
    lines = []
    for metric, title in titles.items():
        lines += [
            f"### {title} (mean over rater pairs)",
            "",
            "| Criterion | Human-Human | Model-Model | Human-Model |",
            "|---|---:|---:|---:|",
        ]
        for criterion, values in report["criteria"].items():
            cells = [fmt(values["pair_types"][t][metric]) for t in PAIR_TYPES]
            lines.append(f"| {criterion} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "### Full consensus (share of items on which every rater of the group agrees)",
        "",
        "| Criterion | Humans | Models | All |",
        "|---|---:|---:|---:|",
    ]
    for criterion, values in report["criteria"].items():
        cells = [fmt(values["full_consensus"][g]["share"]) for g in ("human", "model", "all")]
        lines.append(f"| {criterion} | " + " | ".join(cells) + " |")
    pairs = {t: report["criteria"][CRITERIA[0]]["pair_types"][t]["pairs"] for t in PAIR_TYPES}
    raters = ", ".join(f"{r['name']} ({r['kind']})" for r in report["raters"])
    lines += ["", f"Raters: {raters}; rater pairs: " + ", ".join(f"{t} {n}" for t, n in pairs.items()) + "."]
    return "\n".join(lines) + "\n"
