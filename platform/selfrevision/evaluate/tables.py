"""The judge suite's outputs: results.json / results.csv, the paper's Table 1 in markdown and a
PNG chart of Imp. with its intervals (the files and entries are named in :mod:`.records`).

Table 1 layout: models as row groups, one row per comparison ("⇔ SelfReVision"), the criteria as
columns, each cell "baseline-win ⇔ target-win" in percent, then Imp. (Overall target-win minus
baseline-win, with its bootstrap interval) and +#Inf (extra inference calls per example), one
block of columns per dataset, side by side.
"""

from __future__ import annotations

import io
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pandas as pd

from selfrevision.evaluate.judge import CRITERIA
from selfrevision.evaluate.records import (
    ABSOLUTE_CSV,
    ABSOLUTE_MD,
    IMP_CHART,
    RESULTS_CSV,
    RESULTS_JSON,
    TABLE1_MD,
    AbsoluteResult,
    ComparisonResult,
    results_document,
)
from selfrevision.io import write_bytes_atomic, write_json_atomic, write_text_atomic

SHORT_NAMES = {
    "Coverage": "Coverage",
    "Ordering": "Ordering",
    "Completeness": "Complete",
    "Image-Grounded": "Image.",
    "Overall": "Overall",
}
IMP_CRITERION = "Overall"


def _fmt(value: float | None, digits: int = 0) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _rows(results: list[ComparisonResult]) -> list[tuple[str, str]]:
    """(group, label) rows in order of first appearance, grouped."""
    groups: dict[str, list[str]] = {}
    for r in results:
        labels = groups.setdefault(r.group, [])
        if r.label not in labels:
            labels.append(r.label)
    return [(g, label) for g, labels in groups.items() for label in labels]


def _datasets(results: list[ComparisonResult]) -> list[str]:
    return list(dict.fromkeys(r.dataset for r in results))


def markdown_table1(results: list[ComparisonResult], title: str) -> str:
    datasets = _datasets(results)
    cells = {(r.dataset, r.group, r.label): r for r in results}
    header, align = ["Model", "Comparison"], ["---", "---"]
    for dataset in datasets:
        names = [SHORT_NAMES[c] for c in CRITERIA] + ["Imp. ↑ [95% CI]", "+#Inf"]
        names[0] = f"**{dataset}** {names[0]}"
        header += names
        align += ["---:"] * len(names)
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    previous_group = None
    for group, label in _rows(results):
        row = [f"**{group}**" if group != previous_group else "", f"⇔ {label}"]
        previous_group = group
        for dataset in datasets:
            r = cells.get((dataset, group, label))
            if r is None:
                row += ["–"] * (len(CRITERIA) + 2)
                continue
            row += [
                f"{_fmt(r.criteria[c].baseline_win)} ⇔ {_fmt(r.criteria[c].target_win)}" for c in CRITERIA
            ]
            imp = r.criteria[IMP_CRITERION]
            ci = f" [{_fmt(imp.imp_ci95[0])}, {_fmt(imp.imp_ci95[1])}]" if imp.imp_ci95 else ""
            row += [f"{_fmt(imp.imp)}{ci}", _fmt(r.extra_calls, 1)]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        "Cells: baseline-win % ⇔ target-win %; Imp. = Overall target-win − baseline-win "
        "(bootstrap 95% interval over examples); +#Inf = inference calls per example beyond the "
        "base plan, target minus baseline (best-of-N: 5 samples + 1 selection = 6).",
        "",
    ]
    for r in results:
        unparsed = sum(w.unparsed for w in r.criteria.values())
        errors = sum(w.errors for w in r.criteria.values())
        lines.append(
            f"- {r.dataset} / {r.group} ⇔ {r.label}: n={r.n} (identical plans: {r.identical}, "
            f"without a plan: {r.missing}, unparsed criterion judgments: {unparsed}, judge errors: "
            f"{errors})"
        )
    return "\n".join(lines) + "\n"


def results_frame(results: list[ComparisonResult]) -> pd.DataFrame:
    rows = []
    for r in results:
        for criterion, w in r.criteria.items():
            row = {
                "dataset": r.dataset,
                "group": r.group,
                "label": r.label,
                "target": r.target,
                "baseline": r.baseline,
                "examples": r.n,
                "identical": r.identical,
                "missing": r.missing,
                "extra_calls": r.extra_calls,
                "criterion": criterion,
            }
            for name, value in w.as_dict().items():
                if isinstance(value, list):
                    row[f"{name}_low"], row[f"{name}_high"] = value
                elif value is None and name.endswith("_ci95"):
                    row[f"{name}_low"] = row[f"{name}_high"] = None
                else:
                    row[name] = value
            rows.append(row)
    return pd.DataFrame(rows)


def plot_imp(results: list[ComparisonResult], path: Path) -> None:
    """Horizontal bars of Imp. per criterion and comparison, with the intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets, rows = _datasets(results), _rows(results)
    cells = {(r.dataset, r.group, r.label): r for r in results}
    height = 0.8 / len(CRITERIA)
    fig, axes = plt.subplots(
        1,
        len(datasets),
        figsize=(5.5 * len(datasets) + 1.5, 1.0 + 0.9 * len(rows)),
        sharey=True,
        squeeze=False,
    )
    colours = plt.get_cmap("tab10").colors
    for ax, dataset in zip(axes[0], datasets, strict=True):
        for i, criterion in enumerate(CRITERIA):
            ys, imps, lows, highs = [], [], [], []
            for y, (group, label) in enumerate(rows):
                r = cells.get((dataset, group, label))
                w = r.criteria[criterion] if r else None
                if w is None or w.imp is None:
                    continue
                ys.append(y + (i - (len(CRITERIA) - 1) / 2) * height)
                imps.append(w.imp)
                lows.append(w.imp - w.imp_ci95[0])
                highs.append(w.imp_ci95[1] - w.imp)
            ax.barh(
                ys,
                imps,
                height=height,
                xerr=[lows, highs],
                color=colours[i],
                capsize=2,
                label=SHORT_NAMES[criterion],
                error_kw={"elinewidth": 0.8},
            )
        for y, (group, label) in enumerate(rows):
            if (dataset, group, label) not in cells:
                ax.text(2, y, "not compared", va="center", fontsize=8, color="grey")
        ax.axvline(0, color="black", linewidth=0.8)
        ax.set_xlim(-105, 105)
        ax.set_xlabel("Imp. = target-win % − baseline-win %")
        ax.set_title(dataset)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(range(len(rows)), [f"{g} ⇔ {label}" for g, label in rows])
    axes[0][0].invert_yaxis()
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    write_bytes_atomic(path, buffer.getvalue())


def markdown_absolute(results: list[AbsoluteResult], title: str) -> str:
    header = ["Dataset", "Model", "Plans"] + [SHORT_NAMES[c] for c in CRITERIA] + ["n"]
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in sorted(results, key=lambda r: (r.dataset, r.group)):
        cells = [f"{_fmt(r.criteria[c].mean, 2)}" for c in CRITERIA]
        n = max((s.n for s in r.criteria.values()), default=0)
        lines.append("| " + " | ".join([r.dataset, r.group, r.label, *cells, str(n)]) + " |")
    return "\n".join(lines) + "\n"


def write_tables(
    run_dir: Path,
    results: list[ComparisonResult],
    absolute: list[AbsoluteResult],
    meta: dict[str, Any],
    chart: bool = True,
) -> list[str]:
    """Write every output file; returns their names."""
    title = f"Win rates against the baseline (judge: {meta['judge']}, orders: {meta['orders']})"
    write_json_atomic(run_dir / RESULTS_JSON, results_document(meta, results, absolute))
    write_text_atomic(run_dir / RESULTS_CSV, results_frame(results).to_csv(index=False))
    write_text_atomic(run_dir / TABLE1_MD, markdown_table1(results, title))
    written = [RESULTS_JSON, RESULTS_CSV, TABLE1_MD]
    if chart and results:
        plot_imp(results, run_dir / IMP_CHART)
        written.append(IMP_CHART)
    if absolute:
        rows = [
            {
                "dataset": r.dataset,
                "group": r.group,
                "source": r.source,
                "label": r.label,
                "criterion": c,
                **asdict(s),
            }
            for r in absolute
            for c, s in r.criteria.items()
        ]
        write_text_atomic(run_dir / ABSOLUTE_CSV, pd.DataFrame(rows).to_csv(index=False))
        write_text_atomic(
            run_dir / ABSOLUTE_MD,
            markdown_absolute(absolute, f"Rubric scores (1-5, judge: {meta['judge']})"),
        )
        written += [ABSOLUTE_CSV, ABSOLUTE_MD]
    return written
