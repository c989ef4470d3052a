"""The embodied suite's report: the paper's Table 4 (success by model, method and block count), the
path-trace table when there is one, and a card per case with its initial and final scene.

:func:`case_card` is also what ``gallery.html`` (:func:`write_gallery`) is made of: the gallery
links the images beside it, the report inlines them as thumbnails.
"""

from __future__ import annotations

import csv
import html
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from selfrevision.io import write_text_atomic
from selfrevision.report import page
from selfrevision.report.rundir import RunDir

CASE_IMAGE_PIXELS = 224 * 168


def case_filters(record: dict[str, Any]) -> dict[str, str]:
    return {"method": page.slug(f"{record['model']}/{record['method']}"),
            "verdict": "success" if record.get("success") else "failure",
            "goal": page.slug(record["goal"]), "blocks": str(record["n_blocks"])}


def case_card(record: dict[str, Any], image: Callable[[str], str | None]) -> str:
    """A case: both scenes (``image`` maps a record's relative image path to an ``src``), the
    verdict, the closest goal, the human label and the plan."""
    auto = "success" if record.get("auto_success") else "failure"
    human = record.get("human_label")
    scenes = "".join(page.img(image(record[k]), k) for k in ("initial_image", "final_image") if record.get(k))
    body = (f"<div>{scenes}</div><p>{page.badge(auto, 'ok' if record.get('auto_success') else 'bad')}"
            f"{page.esc(record['goal'])} · {record['n_blocks']} blocks · score {page.fmt(record.get('goal_score'))}</p>"
            f"<p>looks most like: {page.esc(record.get('best_goal'))} · human: "
            f"{'-' if human is None else 'success' if human else 'failure'}</p>"
            + (f"<p>{page.esc(record['error'])}</p>" if record.get("error") else "")
            + (f"<details><summary>plan</summary>{page.pre(record['plan'])}</details>" if record.get("plan") else ""))
    return page.card(record["key"], body, case_filters(record))


def write_gallery(records: Sequence[dict], out_dir: str | Path, title: str = "Embodied cases") -> Path:
    """``gallery.html``: every case, images linked relative to ``out_dir``, in the run reports' page style."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    note = (f"{len(records)} cases: initial and final scene, automatic verdict (score: lower is closer to the "
            "goal's template; success at or below the threshold). Label cases in labels.csv.")
    cases = page.filter_bar(map(case_filters, records)) + page.cards(
        case_card(r, lambda rel: html.escape(rel)) for r in records)
    gallery = out / "gallery.html"
    write_text_atomic(gallery, page.render_page(title, str(out), [page.section("Cases", cases, note)]))
    return gallery


def _csv(run: RunDir, name: str) -> list[dict[str, str]]:
    text = run.text(name)
    return list(csv.DictReader(io.StringIO(text))) if text else []


def build(run: RunDir, summary: dict[str, Any], cards_per_group: int = page.DEFAULT_CARDS_PER_GROUP) -> str:
    blocks = _csv(run, "block_success.csv")
    traces = _csv(run, "trace_success.csv")
    sample = page.Sample(cards_per_group)
    for line in (run.text("cases.jsonl") or "").splitlines():
        record = json.loads(line)
        filters = case_filters(record)
        sample.offer((filters["method"], filters["verdict"]), record["key"], lambda record=record, filters=filters: (
            filters, case_card(record, lambda rel: page.thumbnail(path=run.uri(rel), max_pixels=CASE_IMAGE_PIXELS))))
    chosen = [item for _, item in sample.items()]
    rates = {f"{r['model']} {r['method']} · {r['n_blocks']} blocks": float(r["success_rate"] or 0) for r in blocks}
    sections = [
        page.section("Table 4: success rate by model, method and block count",
                     page.table(["model", "method", "blocks", "cases", "successes", "success rate"],
                                [(r["model"], r["method"], int(r["n_blocks"]), int(r["cases"]), int(r["successes"]),
                                  float(r["success_rate"] or 0)) for r in blocks])
                     + page.charts(page.chart("success rate", page.bar_chart(rates, colour=page.PALETTE[2])))),
    ]
    if traces:
        sections.append(page.section("Path traces: per-step success", page.table(list(traces[0]), [
            list(r.values()) for r in traces])))
    sections.append(page.section("Cases", page.filter_bar(f for f, _ in chosen) + page.cards(
        card for _, card in chosen), f"At most {cards_per_group} cases per model/method and verdict; every case is "
                                     "in gallery.html and labels.csv."))
    subtitle = (f"evaluate suite=embodied · {run.location} · status {summary.get('status', '?')} · "
                f"{summary.get('cases', '?')} cases · executor {summary.get('executor', '?')}")
    return page.render_page("Embodied run report", subtitle, sections)
