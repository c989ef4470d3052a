"""The distill run's report: the summary as charts, then example cards with every attempt.

Built in one streaming pass over each model's shards (one shard in memory at a time, only the
columns a card or a chart needs), so a 160K-example run costs what its largest shard costs:

- charts come from aggregates updated per row (counters, not rows);
- cards are a bounded sample per (model, outcome, error reason) group
  (:class:`~selfrevision.report.page.Sample`, ``cards_per_group`` each, by example id), drawn
  (thumbnails read) only for the rows that are still in the sample at the end.

Engine time per stage is not in the trace (a step records tokens, not time), so the engine-time
chart is per model: the run's wall time against the time its engines had a call in flight (the
examples' ``engine_busy_s`` shares summed; see :class:`~selfrevision.distill.runner.BusyClock`).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import pyarrow.parquet as pq

from selfrevision.distill.flags import FAILED_ATTEMPT_FLAGS
from selfrevision.distill.records import shard_columns
from selfrevision.distill.results import BASE_STAGES
from selfrevision.distill.stats import STATS_COLUMNS, DistillStats, error_reason, outcome, stage_role
from selfrevision.io import list_shards
from selfrevision.report import page
from selfrevision.report.rundir import RunDir

# The columns of the distill job's shards a card or a chart uses.
COLUMNS = shard_columns("example_id", "model", "image_path", "image_bytes", "request", "p0", "final_plan",
                        *STATS_COLUMNS, "trace", "finished_at", "engine_busy_s")


def _reason(error: str | None) -> str:
    """The error's kind as the job's summary counts it (:func:`error_reason`), as a filter value."""
    return page.slug(error_reason(error)) if error else "none"


def _outcome(row: dict[str, Any]) -> str:
    return outcome(row["error"], row["improved"])


def _filters(row: dict[str, Any]) -> dict[str, str]:
    return {"model": page.slug(row["model"]), "outcome": _outcome(row), "reason": _reason(row["error"])}


@dataclass
class ModelStats:
    """What the charts of one model need, accumulated row by row: the job's tally of its results
    (the figures its ``summary.json`` has, with the same denominators) and its calls by stage."""

    totals: DistillStats = field(default_factory=DistillStats)
    # (when, examples): each example's own finish time, or (shard mtime, its rows) for a shard
    # written before shards carried finished_at
    finish_times: list[tuple[float, int]] = field(default_factory=list)
    # role -> calls whose reply did not parse (a verify without yes/no, a p0 without plan structure)
    unparsed: Counter = field(default_factory=Counter)
    # the shares of their engine's busy time of the examples this start of the run finished (those
    # since ``since``), summed; None: no such example, or shards from before the column
    engine_busy_s: float | None = None
    since: float | None = None

    def add(self, row: dict[str, Any], steps: list[dict[str, Any]]) -> None:
        self.totals.add_row(row, steps)
        self.unparsed.update(stage_role(s.get("stage") or "?") for s in steps if s.get("parse_ok") is False)
        if row.get("finished_at") is not None:
            self.finish_times.append((row["finished_at"], 1))
        if row.get("engine_busy_s") is not None and (row.get("finished_at") or 0.0) >= (self.since or 0.0):
            self.engine_busy_s = (self.engine_busy_s or 0.0) + row["engine_busy_s"]


def _verdict_badge(step: dict[str, Any]) -> str:
    if step.get("verdict") is None:
        return ""
    margin = f" margin {step['margin']:+.3f}" if step.get("margin") is not None else ""
    return page.badge(f"{'yes' if step['verdict'] else 'no'}{margin}", "ok" if step["verdict"] else "bad")


def _attempt_groups(steps: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    """The trace after p0, one group per (round, attempt); calls outside an attempt stand alone."""
    groups: list[tuple[Any, list[dict[str, Any]]]] = []
    for step in steps:
        if step.get("stage") in BASE_STAGES and not step.get("round"):
            continue  # p0: shown on its own
        key = (step.get("round"), step.get("attempt")) if step.get("attempt") is not None else None
        if key is not None and groups and groups[-1][0] == key:
            groups[-1][1].append(step)
        else:
            groups.append((key, [step]))
    titled = []
    for key, members in groups:
        first = members[0]
        title = f"round {key[0]} · attempt {key[1]}" if key else f"round {first.get('round')} · {first['stage']}"
        titled.append((title, members))
    return titled


def _accepted(members: list[dict[str, Any]]) -> bool | None:
    """Whether an attempt's verify calls accepted it (a swapped call must say no); None: no verify."""
    verdicts = [s for s in members if s.get("verdict") is not None]
    if not verdicts:
        return None
    first, swapped = verdicts[0], [s for s in verdicts[1:] if s["stage"].endswith("_swapped")]
    return bool(first["verdict"]) and not any(s["verdict"] for s in swapped)


def _attempts_html(steps: list[dict[str, Any]]) -> str:
    parts = []
    for title, members in _attempt_groups(steps):
        accepted = _accepted(members)
        failed = any(s.get("flag") in FAILED_ATTEMPT_FLAGS for s in members)
        state = (page.badge("accepted", "ok") if accepted else page.badge("rejected", "bad") if accepted is False
                 else page.badge("failed", "bad") if failed else page.badge("no verify"))
        body = "".join(
            f"<div>{page.esc(s['stage'])} {_verdict_badge(s)}"
            f"{page.badge(s['flag']) if s.get('flag') else ''}{page.pre(s['output']) if s.get('output') else ''}</div>"
            for s in members)
        parts.append(f"<details><summary>{page.esc(title)} {state}</summary>{body}</details>")
    return "".join(parts)


def _sampled(row: dict[str, Any], steps: list[dict[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """What a sampled row keeps until its card is drawn: an input's image bytes (which may be
    large) become their thumbnail at once; a path is read only if the row stays in the sample."""
    data = row.pop("image_bytes", None)
    if data:
        row["thumbnail"] = page.thumbnail(data)
    return row, steps


def distill_card(row: dict[str, Any], steps: list[dict[str, Any]]) -> str:
    outcome = _outcome(row)
    thumb = row.get("thumbnail") or page.thumbnail(path=row.get("image_path"))
    badges = page.badge(outcome, {"improved": "ok", "error": "bad"}.get(outcome, "")) + page.badge(
        f"{row['n_calls']} calls · {row['rounds']} round{'' if row['rounds'] == 1 else 's'}")
    body = [page.img(thumb, row.get("image_path") or ""), f"<p>{badges}</p>",
            f"<p><b>Request</b>: {page.esc(row['request'])}</p>"]
    if row["error"]:
        body.append(f"<p><b>Error</b>: {page.esc(row['error'])}</p>")
    if row["p0"] is not None:
        body.append(f"<details><summary>p0</summary>{page.pre(row['p0'])}</details>")
    if steps:
        body.append(f"<details><summary>attempts ({len(steps)} calls)</summary>{_attempts_html(steps)}</details>")
    if row["final_plan"] is not None:
        body.append(f"<details open><summary>final plan (word diff against p0)</summary>"
                    f"{page.word_diff(row['p0'], row['final_plan'])}</details>")
    return page.card(f"{row['model']} · {row['example_id']}", "".join(body), _filters(row))


def _throughput(times: list[tuple[float, int]]) -> list[tuple[float, float]]:
    """Examples finished by each moment, in minutes since the first finished (a point at 0 examples
    first, so a run whose examples finished together still draws a line)."""
    if not times:
        return []
    times = sorted(times)
    start, done, points = times[0][0], 0, [(0.0, 0.0)]
    for mtime, n in times:
        done += n
        points.append(((mtime - start) / 60.0, float(done)))
    return points


def _model_sections(name: str, stats: ModelStats, summary: dict[str, Any] | None, wall: float | None) -> str:
    """``wall``: this start's wall time, to which its examples' engine-busy shares compare."""
    totals = stats.totals
    rounds = {f"{r} round{'s' if r != 1 else ''}": n for r, n in sorted(totals.improved_rounds.items())}
    rounds["not improved"] = totals.not_improved_rounds.total()
    calls = {str(k): n for k, n in sorted(totals.ok_calls.items())}
    tokens = {r: totals.role_prompt_tokens[r] + totals.role_completion_tokens[r] for r in totals.role_calls}
    # The run's wall time against its engines' busy time, never the examples' summed times: examples
    # overlap, so those add up to many times the run's.
    time_split = {"this start's wall time": wall or 0.0,
                  "engines busy (a call in flight), summed over replicas": stats.engine_busy_s or 0.0}
    errors = Counter()
    for reason, n in totals.error_reasons.most_common():
        errors[_reason(reason)] += n
    cost = (summary or {}).get("cost_by_role") or {}
    role_rows = [(r, totals.role_calls[r], stats.unparsed[r], totals.role_prompt_tokens[r],
                  totals.role_completion_tokens[r], page.fmt(cost.get(r))) for r in totals.role_calls]
    # The tally's figures are this report's own count of the shards (a summary written before a
    # later resume would be stale); the summary adds what the shards do not know.
    figures = {**(summary or {}), **totals.as_dict()}
    overview = page.key_values({k: v for k, v in figures.items()
                                if k in ("input", "done", "ok", "errors", "improved", "improved_rate",
                                         "calls_per_example", "examples_per_s", "cost_usd", "strategy", "engine",
                                         "path")})
    body = page.charts(
        page.chart("examples by outcome (improved: by rounds run)", page.bar_chart(rounds)),
        page.chart("calls per example (examples without error)", page.bar_chart(calls, colour=page.PALETTE[2])),
        page.chart("tokens by role (prompt + completion)", page.bar_chart(tokens, colour=page.PALETTE[1])),
        page.chart("this start's time, s", page.bar_chart(time_split, colour=page.PALETTE[4], unit=" s")
                   if wall is not None and stats.engine_busy_s is not None
                   else "<p class=note>no wall time or engine busy time recorded for this run</p>"),
        page.chart("examples finished over the run",
                   page.line_chart({name: _throughput(stats.finish_times)}, x_label="minutes since the first finished",
                                   y_label="examples")),
        page.chart("errors by reason", page.bar_chart(dict(errors.most_common()), colour=page.PALETTE[3])
                   if errors else "<p class=note>no errors</p>"),
    )
    return page.section(f"Model {name}: {totals.done:,} examples", overview + body
                        + page.table(["role", "calls", "unparsed", "prompt tokens", "completion tokens", "cost, USD"],
                                     role_rows))


def build(run: RunDir, summary: dict[str, Any], cards_per_group: int = page.DEFAULT_CARDS_PER_GROUP) -> str:
    models = summary.get("models") or {}
    names = [n for n in run.subdirs() if run.is_dir(n, "shards")]
    sample = page.Sample(cards_per_group)
    sections = []
    for name in names:
        stats = ModelStats(since=summary.get("started_at"))
        shards = list_shards(run.uri(name, "shards"))
        infos = run.fs.get_file_info(shards) if shards else []
        for path, info in zip(shards, infos, strict=True):
            with pq.ParquetFile(path, filesystem=run.fs) as shard:  # one footer read: schema and columns
                # a shard of a run from before a column existed (e.g. image_bytes) is read without it
                table = shard.read(columns=[c for c in COLUMNS if c in shard.schema_arrow.names])
            if "finished_at" not in table.column_names or table["finished_at"].null_count == table.num_rows:
                stats.finish_times.append((info.mtime.timestamp() if info.mtime else 0.0, table.num_rows))
            for row in table.to_pylist():
                steps = json.loads(row["trace"] or "[]")
                stats.add(row, steps)
                sample.offer((name, _outcome(row), _reason(row["error"])), row["example_id"],
                             lambda row=row, steps=steps: _sampled(row, steps))
            del table
        sections.append(_model_sections(name, stats, models.get(name) or run.json(name, "summary.json"),
                                        summary.get("wall_time_s")))
    chosen = [row_steps for _, row_steps in sample.items()]
    note = (f"At most {cards_per_group} cards per model, outcome and error reason: a uniform sample "
            "(smallest hash of the example id), the same on every rebuild.")
    examples = (page.filter_bar((_filters(row) for row, _ in chosen), {"reason": "error reason"})
                + page.cards(distill_card(row, steps) for row, steps in chosen))
    sections.append(page.section("Examples", examples, note))
    status = summary.get("status", "?")
    subtitle = (f"distill · {run.location} · status {status} · {summary.get('input', '?')} inputs · "
                f"wall time {page.fmt(summary.get('wall_time_s'))} s")
    return page.render_page("Distill run report", subtitle, sections)
