"""The prepare job's driver: list and select, resume, stream the pipeline into shards, account.

``jobs/prepare.py`` is only ``run_job("prepare", PrepareConfig, run_prepare)``.

Outputs, under the run directory: ``decisions/`` (one row per image: kept, filtered with its
reasons, or error) and ``pairs/`` (one row per generated request, the distill job's ``input=``).

Why the driver writes the shards (rather than the actors): the rows are small (text and
numbers; the model images are dropped before they leave the last stage), so streaming them to the
driver costs little, and in return (1) shards hold ``output.shard_rows`` images however small the
model batches are — about 50 shards instead of thousands for the paper's selection, which keeps resume
scans and readers fast; (2) an image's pairs are always written before its decision, so a
decision on disk means the image is completely done, and pairs without a decision (a crash
between the two writes) are removed on the next start; (3) the progress bar, the W&B metrics and
the summary come from the same stream that is written. Resume: ids in ``decisions/`` are skipped
before any byte is read; the shards' content-derived names and the final deduplication leave
every image and every pair exactly once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections import Counter, defaultdict
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipelines.prepare import EngineFactory, build_dataset
from selfrevision.io import ShardWriter, deduplicate_shards, iter_shards, list_shards, scan_done_ids
from selfrevision.io.filesystems import resolve_filesystem
from selfrevision.paths import conf_dir
from selfrevision.prepare.config import PrepareConfig
from selfrevision.prepare.records import DECISION_SCHEMA, ERROR, FILTERED, KEPT, PAIR_SCHEMA, pair_rows
from selfrevision.prepare.select import category_counts, select_images, wanted_categories
from selfrevision.prepare.sources import list_candidates, open_input
from selfrevision.progress import Progress
from selfrevision.runtime import RunContext, init_ray
from selfrevision.tracking import Tracker

log = logging.getLogger(__name__)
STAGES = ("filter", "goals")


class OutputWriter:
    """Buffers decided rows and writes them as pairs shards then decisions shards."""

    def __init__(self, decisions_dir: str, pairs_dir: str, shard_rows: int, flush_every_s: float) -> None:
        self.decisions = ShardWriter(decisions_dir, id_column="image_id", schema=DECISION_SCHEMA)
        self.pairs = ShardWriter(pairs_dir, id_column="pair_id", schema=PAIR_SCHEMA)
        self.shard_rows = shard_rows
        self.flush_every_s = flush_every_s
        self._rows: list[dict[str, Any]] = []
        self._last_flush = time.time()

    def add(self, rows: list[dict[str, Any]]) -> None:
        self._rows.extend(rows)
        while len(self._rows) >= self.shard_rows:
            self._write(self.shard_rows)
        if self._rows and time.time() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        """Write whatever is buffered (at the end, and every ``flush_every_s`` on slow runs)."""
        self._write(len(self._rows))
        self._last_flush = time.time()

    close = flush

    def _write(self, n: int) -> None:
        chunk, self._rows = self._rows[:n], self._rows[n:]
        if chunk:  # pairs first: a decision on disk means the image is completely done
            self.pairs.write([p for row in chunk for p in pair_rows(row)])
            self.decisions.write([{name: row.get(name) for name in DECISION_SCHEMA.names} for row in chunk])


def drop_orphan_pairs(pairs_dir: str, done: set[str]) -> int:
    """Remove pairs whose image has no decision (written just before an interrupted run stopped)."""
    removed = 0
    fs, _ = resolve_filesystem(pairs_dir)
    writer = ShardWriter(pairs_dir, id_column="pair_id", schema=PAIR_SCHEMA)
    done_ids = pa.array(sorted(done), pa.string())
    for path in list_shards(pairs_dir):
        ids = pq.read_table(path, columns=["image_id"], filesystem=fs).column("image_id")
        decided = pc.is_in(ids, value_set=done_ids)
        if pc.all(decided).as_py():
            continue
        kept = pq.read_table(path, filesystem=fs).filter(decided)
        if kept.num_rows:
            writer.write(kept)  # a new shard first: a crash here leaves duplicates, which dedup removes
        fs.delete_file(path)
        removed += ids.length() - kept.num_rows
    return removed


class RunStats:
    """Counts of this run's stream, for the progress metrics and the summary."""

    def __init__(self) -> None:
        self.started = time.time()
        self.status: Counter = Counter()
        self.reasons: Counter = Counter()
        self.categories: dict[str, Counter] = defaultdict(Counter)
        self.nodes: Counter = Counter()
        self.pairs = 0
        self.usage = empty_usage()

    def add(self, rows: list[dict[str, Any]]) -> None:
        for row in rows:
            self.status[row["status"]] += 1
            self.reasons.update(row["reasons"] or [])
            self.categories[row["category"] or ""][row["status"]] += 1
            self.nodes[row["node_id"]] += 1
            self.pairs += row["n_pairs"] or 0
        add_usage(self.usage, rows)

    @property
    def processed(self) -> int:
        return sum(self.status.values())

    def metrics(self, cfg: PrepareConfig) -> dict[str, float]:
        elapsed = max(time.time() - self.started, 1e-9)
        decided = max(self.processed, 1)
        metrics = {
            "images_per_s": self.processed / elapsed,
            "processed": self.processed,
            "kept": self.status[KEPT],
            "filtered": self.status[FILTERED],
            "errors": self.status[ERROR],
            "pairs": self.pairs,
            "keep_rate": self.status[KEPT] / decided,
        }
        metrics.update({f"reason/{reason}": n for reason, n in self.reasons.items()})
        metrics.update({f"reason_rate/{reason}": n / decided for reason, n in self.reasons.items()})
        metrics.update(
            {
                f"keep_rate/{category or 'none'}": counts[KEPT] / max(sum(counts.values()), 1)
                for category, counts in self.categories.items()
            }
        )
        for stage, usage in costed_usage(cfg, self.usage).items():
            metrics.update({f"{stage}/{key}": value for key, value in usage.items() if key != "model"})
        return metrics


def empty_usage() -> dict[str, Counter]:
    return {stage: Counter() for stage in STAGES}


def add_usage(usage: dict[str, Counter], rows: list[dict[str, Any]]) -> None:
    """Calls and tokens per stage (a row's ``*_attempts`` are the calls made for it)."""
    for row in rows:
        for stage, prefix in (("filter", "filter"), ("goals", "goal")):
            usage[stage]["calls"] += row[f"{prefix}_attempts"] or 0
            usage[stage]["prompt_tokens"] += row[f"{prefix}_prompt_tokens"] or 0
            usage[stage]["completion_tokens"] += row[f"{prefix}_completion_tokens"] or 0


def costed_usage(cfg: PrepareConfig, usage: dict[str, Counter]) -> dict[str, dict[str, Any]]:
    out = {}
    for stage in STAGES:
        model = cfg.stage_model(stage)
        counts = usage[stage]
        entry: dict[str, Any] = {
            "model": model.name,
            "calls": counts["calls"],
            "prompt_tokens": counts["prompt_tokens"],
            "completion_tokens": counts["completion_tokens"],
        }
        price = cfg.price(model)
        if price is not None:
            entry["cost_usd"] = round(
                counts["prompt_tokens"] / 1e6 * price.prompt_usd_per_mtok
                + counts["completion_tokens"] / 1e6 * price.completion_usd_per_mtok,
                6,
            )
        out[stage] = entry
    return out


def totals(cfg: PrepareConfig, decisions_dir: str, pairs_dir: str, selected: pa.Table) -> dict[str, Any]:
    """What the outputs hold now (every run of this run directory together)."""
    columns = [
        "status",
        "stage",
        "category",
        "reasons",
        "filter_attempts",
        "filter_prompt_tokens",
        "filter_completion_tokens",
        "goal_attempts",
        "goal_prompt_tokens",
        "goal_completion_tokens",
    ]
    status, reasons, stages = Counter(), Counter(), Counter()
    by_category: dict[str, Counter] = defaultdict(Counter)
    for category, n in category_counts(selected).items():
        by_category[category]["selected"] = n
    usage = empty_usage()
    # One shard at a time: the driver's memory stays that of one shard at any input size.
    for shard in iter_shards(decisions_dir, columns=columns):
        rows = shard.to_pylist()
        for r in rows:
            status[r["status"]] += 1
            by_category[r["category"] or ""][r["status"]] += 1
            reasons.update(r["reasons"] or [])
            stages[f"{r['stage']}:{r['status']}"] += 1
        add_usage(usage, rows)
    decided = sum(status.values())
    pairs = sum(shard.num_rows for shard in iter_shards(pairs_dir, columns=["pair_id"]))
    return {
        "decisions": decided,
        "kept": status[KEPT],
        "filtered": status[FILTERED],
        "errors": status[ERROR],
        "keep_rate": status[KEPT] / max(decided, 1),
        "pairs": pairs,
        "by_reason": dict(reasons.most_common()),
        "by_stage": dict(stages),
        "by_category": {
            category: {
                **counts,
                "keep_rate": counts[KEPT] / max(sum(counts[s] for s in (KEPT, FILTERED, ERROR)), 1),
            }
            for category, counts in sorted(by_category.items())
        },
        "usage": costed_usage(cfg, usage),
    }


def run_prepare(
    cfg: PrepareConfig, ctx: RunContext, engine_factory: EngineFactory | None = None
) -> dict[str, Any]:
    """Run (or resume) the prepare job into ``ctx.run_dir``; returns the summary."""
    tree, input_format = open_input(cfg)  # input errors surface before Ray starts
    wanted, unmapped = wanted_categories(cfg.select, input_format, conf_dir())
    listing = list_candidates(cfg, tree, input_format, wanted)
    if listing.missing_categories:
        log.warning("categories with no images in the input: %s", ", ".join(listing.missing_categories))
    selected = select_images(listing.table, cfg.select, cfg.seed, cfg.limit)
    decisions_dir, pairs_dir = ctx.uri("decisions"), ctx.uri("pairs")
    done = scan_done_ids(decisions_dir, id_column="image_id")
    orphans = drop_orphan_pairs(pairs_dir, done)
    todo = selected.filter(
        pc.invert(pc.is_in(selected.column("image_id"), value_set=pa.array(sorted(done), pa.string())))
    )
    log.info(
        "%s input %s: %d listed, %d selected, %d already done, %d to do",
        input_format,
        cfg.input,
        listing.table.num_rows,
        selected.num_rows,
        selected.num_rows - todo.num_rows,
        todo.num_rows,
    )
    tracker = Tracker(cfg.wandb, ctx.run_dir, cfg.run_name, cfg.model_dump(mode="json"), job_type="prepare")
    writer = OutputWriter(decisions_dir, pairs_dir, cfg.output.shard_rows, cfg.output.flush_every_s)
    stats = RunStats()
    last_log = time.time()
    if todo.num_rows:
        init_ray(cfg)
        dataset = build_dataset(cfg, todo, listing, engine_factory)
        with (
            Progress("prepare", todo.num_rows, "img", cfg.log_every_s, bar=cfg.progress) as progress,
            contextlib.closing(writer),  # a failing run still writes what it decided
        ):
            for batch in dataset.iter_batches(batch_size=None, batch_format="pyarrow"):
                rows = batch.drop_columns(["model_image"]).to_pylist()
                writer.add(rows)
                stats.add(rows)
                progress.update(len(rows), errors=sum(r["status"] == ERROR for r in rows),
                                kept=stats.status[KEPT], filtered=stats.status[FILTERED])
                if time.time() - last_log >= cfg.log_every_s:
                    last_log = time.time()
                    tracker.log(stats.metrics(cfg))
    wall = time.time() - stats.started
    tracker.log(stats.metrics(cfg))
    duplicates = {
        "decisions": deduplicate_shards(decisions_dir, id_column="image_id"),
        "pairs": deduplicate_shards(pairs_dir, id_column="pair_id"),
    }
    total = totals(cfg, decisions_dir, pairs_dir, selected)
    summary = {
        "input": cfg.input,
        "format": input_format,
        "categories": {
            "requested": len(wanted) if wanted is not None else "all",
            "paper_categories_without_folder": unmapped,
            "missing_in_input": listing.missing_categories,
        },
        "listed": listing.table.num_rows,
        "selected": selected.num_rows,
        "already_done": selected.num_rows - todo.num_rows,
        "this_run": {
            "processed": stats.processed,
            "wall_s": round(wall, 3),
            "images_per_s": stats.processed / max(wall, 1e-9),
            "status": dict(stats.status),
            "reasons": dict(stats.reasons),
            "pairs": stats.pairs,
            "nodes": dict(stats.nodes),
            "usage": costed_usage(cfg, stats.usage),
        },
        "totals": total,
        "duplicates_removed": duplicates,
        "orphan_pairs_removed": orphans,
        "outputs": {"decisions": decisions_dir, "pairs": pairs_dir},
    }
    _track_final(tracker, summary)
    print(json.dumps({k: total[k] for k in ("decisions", "kept", "filtered", "errors", "pairs")}))
    return summary


def _track_final(tracker: Tracker, summary: dict[str, Any]) -> None:
    total = summary["totals"]
    tracker.log_table(
        "keep_rate_by_category",
        ["category", "selected", "kept", "filtered", "error", "keep_rate"],
        [
            [c, v.get("selected", 0), v.get(KEPT, 0), v.get(FILTERED, 0), v.get(ERROR, 0), v["keep_rate"]]
            for c, v in total["by_category"].items()
        ],
    )
    flat = {k: total[k] for k in ("decisions", "kept", "filtered", "errors", "keep_rate", "pairs")}
    flat.update({f"reason/{k}": v for k, v in total["by_reason"].items()})
    flat.update({f"keep_rate/{c or 'none'}": v["keep_rate"] for c, v in total["by_category"].items()})
    for stage, usage in total["usage"].items():
        flat.update({f"{stage}/{k}": v for k, v in usage.items() if k != "model"})
    flat["images_per_s"] = summary["this_run"]["images_per_s"]
    tracker.summary(flat)
    tracker.finish()
