"""Tables, gallery and human labels for the embodied suite.

- :func:`write_block_table`: the paper's Table 4 (success rate by model, method and block count)
  as ``block_success.csv`` and ``block_success.md``.
- :func:`write_trace_table`: the per-step trace success rate by model and method
  (``trace_success.csv`` / ``.md``).
- :func:`write_label_sheet`: ``labels.csv``, a label sheet for the cases that ``gallery.html``
  (:func:`selfrevision.report.embodied.write_gallery`) shows, so a person can check the scorer.
- Human labels: a CSV with columns ``key`` and ``human_label`` (``1``/``0``, ``yes``/``no``,
  ``true``/``false``, ``success``/``failure``; blank = not labelled; other columns such as
  ``rater`` or ``notes`` are ignored). ``key`` is a record's ``model/method/scene/goal`` key, as
  in the gallery and the label sheet. :func:`apply_human_labels` makes a label the record's
  ``success`` (the automatic verdict stays in ``auto_success``) and reports the agreement.
"""

from __future__ import annotations

import csv
import io
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from selfrevision.errors import ConfigError
from selfrevision.io import write_json_atomic, write_text_atomic
from selfrevision.stats import cohen_kappa

_TRUE = {"1", "yes", "y", "true", "t", "success", "pass"}
_FALSE = {"0", "no", "n", "false", "f", "failure", "fail"}


def _rate(hits: int, total: int) -> float | None:
    return round(hits / total, 4) if total else None


def _fmt(rate: float | None) -> str:
    return "-" if rate is None else f"{rate:.2f}"


def write_block_table(records: Sequence[dict], out_dir: str | Path) -> dict[str, Path]:
    """Success rate per (model, method, block count), as CSV rows and the paper's layout in markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, str, int], list[bool]] = defaultdict(list)
    for r in records:
        groups[(r["model"], r["method"], r["n_blocks"])].append(bool(r["success"]))
    rows = [{"model": m, "method": k, "n_blocks": n, "cases": len(v), "successes": sum(v),
             "success_rate": _rate(sum(v), len(v))} for (m, k, n), v in sorted(groups.items())]
    csv_path = out / "block_success.csv"
    _write_csv(csv_path, rows, ["model", "method", "n_blocks", "cases", "successes", "success_rate"])
    columns = sorted({(m, k) for m, k, _ in groups})
    counts = sorted({n for _, _, n in groups})
    lines = ["| | " + " | ".join(f"{m} {k}" for m, k in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    for n in counts:
        cells = []
        for m, k in columns:
            v = groups.get((m, k, n), [])
            cells.append(_fmt(_rate(sum(v), len(v))))
        lines.append(f"| {n} Blocks | " + " | ".join(cells) + " |")
    md_path = out / "block_success.md"
    write_text_atomic(md_path, "Success rate of the block-building cases (automatic or human verdict).\n\n"
                      + "\n".join(lines) + "\n")
    return {"csv": csv_path, "markdown": md_path}


def write_trace_table(records: Sequence[dict], out_dir: str | Path) -> dict[str, Path]:
    """Per-step trace success rate per (model, method), with the rate of each check."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["model"], r["method"])].append(r)
    rows = []
    for (model, method), group in sorted(groups.items()):
        row = {"model": model, "method": method, "steps": len(group),
               "successes": sum(r["success"] for r in group),
               "success_rate": _rate(sum(r["success"] for r in group), len(group))}
        for check in ("parsed", "events_ok", "grasp_ok", "release_ok"):
            row[check] = _rate(sum(bool(r["check"].get(check)) for r in group), len(group))
        rows.append(row)
    fields = ["model", "method", "steps", "successes", "success_rate", "parsed", "events_ok", "grasp_ok",
              "release_ok"]
    csv_path = out / "trace_success.csv"
    _write_csv(csv_path, rows, fields)
    lines = ["| model | method | steps | trace success | parsed | gripper events | grasp | release |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['model']} | {r['method']} | {r['steps']} | {_fmt(r['success_rate'])} | {_fmt(r['parsed'])} "
              f"| {_fmt(r['events_ok'])} | {_fmt(r['grasp_ok'])} | {_fmt(r['release_ok'])} |" for r in rows]
    md_path = out / "trace_success.md"
    write_text_atomic(md_path, "Share of plan steps whose predicted path succeeds in the block world.\n\n"
                      + "\n".join(lines) + "\n")
    return {"csv": csv_path, "markdown": md_path}


def _write_csv(path: Path, rows: list[dict], fields: list[str]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def write_label_sheet(records: Sequence[dict], out_dir: str | Path) -> Path:
    """``labels.csv``: a sheet to label, one row per case, read back by :func:`read_human_labels`
    (the cases' pictures are in ``gallery.html``, :func:`selfrevision.report.embodied.write_gallery`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sheet = out / "labels.csv"
    _write_csv(sheet, [{"key": r["key"], "goal": r["goal"], "auto_success": int(bool(r["auto_success"])),
                        "human_label": "", "notes": ""} for r in records],
               ["key", "goal", "auto_success", "human_label", "notes"])
    return sheet


def read_human_labels(path: str | Path) -> dict[str, bool]:
    """``{key: label}`` from a label CSV (see the module docstring); blank labels are skipped."""
    path = Path(path)
    labels: dict[str, bool] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"key", "human_label"} <= set(reader.fieldnames):
            raise ConfigError(f"{path}: a label CSV needs the columns 'key' and 'human_label'")
        for line, row in enumerate(reader, start=2):
            value = (row["human_label"] or "").strip().lower()
            if not value:
                continue
            if value not in _TRUE | _FALSE:
                raise ConfigError(f"{path} line {line}: human_label {row['human_label']!r} is not a yes/no value")
            labels[row["key"].strip()] = value in _TRUE
    return labels


@dataclass
class Agreement:
    """How automatic verdicts compare with human labels."""

    labelled: int = 0
    agree: int = 0
    rate: float | None = None
    kappa: float | None = None
    # counts of (automatic, human) verdicts: "auto_yes_human_no" etc.
    table: dict[str, int] = field(default_factory=dict)
    unknown_keys: list[str] = field(default_factory=list)


def apply_human_labels(records: list[dict], labels: dict[str, bool]) -> Agreement:
    """Set ``human_label`` and ``success`` of labelled records (in place) and measure agreement."""
    by_key = {r["key"]: r for r in records}
    agreement = Agreement(unknown_keys=sorted(set(labels) - set(by_key)))
    table = {f"auto_{a}_human_{h}": 0 for a in ("yes", "no") for h in ("yes", "no")}
    for key, label in labels.items():
        record = by_key.get(key)
        if record is None:
            continue
        record["human_label"] = label
        record["success"] = label
        table[f"auto_{'yes' if record['auto_success'] else 'no'}_human_{'yes' if label else 'no'}"] += 1
    n = sum(table.values())
    agreement.labelled, agreement.table = n, table
    if n:
        agreement.agree = table["auto_yes_human_yes"] + table["auto_no_human_no"]
        agreement.rate = round(agreement.agree / n, 4)
        auto = {k: str(by_key[k]["auto_success"]) for k in labels if k in by_key}
        human = {k: str(v) for k, v in labels.items() if k in by_key}
        kappa = cohen_kappa(auto, human)
        agreement.kappa = None if kappa is None else round(kappa, 4)
    return agreement


def write_agreement(agreement: Agreement, out_dir: str | Path) -> Path:
    path = Path(out_dir) / "label_agreement.json"
    write_json_atomic(path, asdict(agreement))
    return path
