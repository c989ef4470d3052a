"""The export job's driver: plan the rows, write them split by split, the card, then the upload.

``jobs/export.py`` is only ``run_job("export", ExportConfig, run_export)``. The first pass over
the shards decides every row's split by the train job's rule (:func:`selfrevision.export.rows.plan_export`);
the second reads the shards again one at a time, only the columns the format needs, and hands
each kept row's record to the split writer, which holds at most ``rows_per_file`` records per
split. No Ray: the job reads and writes files in the driver. The upload is ``huggingface_hub``'s
``create_repo`` and ``upload_folder`` of the finished folder; the folder is also logged to W&B as a
``dataset`` artifact (``export-<run_name>``, the name its card records for the train job to use).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from selfrevision.errors import ConfigError
from selfrevision.export.card import render_card
from selfrevision.export.config import ExportConfig
from selfrevision.export.formats import READS, features, to_record
from selfrevision.export.provenance import read_run
from selfrevision.export.rows import ExportPlan, plan_export
from selfrevision.export.writer import CARD, SplitWriter, check_folder, prepare_folder
from selfrevision.io import iter_shards
from selfrevision.io.filesystems import is_remote
from selfrevision.runtime import RunContext
from selfrevision.tracking import Tracker, export_artifact_name


def output_folder(cfg: ExportConfig, ctx: RunContext) -> Path:
    if cfg.output and is_remote(cfg.output):
        raise ConfigError(f"output={cfg.output!r}: a local folder (push_to_hub= uploads it to the Hub)")
    return Path(cfg.output).expanduser().resolve() if cfg.output else ctx.path("dataset")


def write_records(cfg: ExportConfig, plan: ExportPlan, writer: SplitWriter, parse_plan) -> None:
    """The second pass: each kept row's record to its split (the first row with an id, as the plan kept it);
    it consumes ``plan.split_of``."""
    present = plan.schema.names
    columns = present if cfg.format == "full" else [c for c in READS[cfg.format] if c in present]
    for table in iter_shards(plan.shards, columns=columns):
        for row in table.to_pylist():
            split = plan.split_of.pop(row["example_id"], None)
            if split is not None:
                writer.add(split, to_record(cfg.format, row, plan.spec, cfg.image_root, parse_plan))


def push(cfg: ExportConfig, folder: Path) -> str:
    """The folder to the Hub dataset repo ``push_to_hub`` (created if missing); the commit's URL."""
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(cfg.push_to_hub, repo_type="dataset", private=cfg.private, exist_ok=True)
    commit = api.upload_folder(repo_id=cfg.push_to_hub, repo_type="dataset", folder_path=str(folder),
                               commit_message=f"SelfReVision export ({cfg.format}) of {cfg.input}")
    return commit.commit_url


def track(cfg: ExportConfig, ctx: RunContext, folder: Path, metadata: dict[str, Any]) -> None:
    """The exported folder as this run's ``dataset`` artifact, under the name its card records."""
    tracker = Tracker(cfg.wandb, ctx.run_dir, cfg.run_name, cfg.model_dump(mode="json"), job_type="export")
    tracker.log_dataset(str(folder), metadata, name=export_artifact_name(cfg.run_name))
    tracker.finish()


def run_export(cfg: ExportConfig, ctx: RunContext) -> dict[str, Any]:
    import datasets

    datasets.disable_progress_bars()  # one bar per parquet file: the job prints its own lines
    folder = output_folder(cfg, ctx)
    check_folder(folder)  # before the run is read: a wrong output= costs nothing
    plan = plan_export(cfg)
    print(f"export: {plan.counts['train']} train / {plan.counts['dev']} dev rows of {plan.shards} as {cfg.format} "
          f"to {folder}", flush=True)
    prepare_folder(folder)
    run = read_run(plan.run_dir, plan.model)
    schema = features(cfg.format, plan.schema)
    writer = SplitWriter(folder, schema, cfg.rows_per_file)
    write_records(cfg, plan, writer, run.plan_parser())
    totals = writer.close()
    render_card(cfg, plan, run, schema, totals).save(folder / CARD)
    pushed = push(cfg, folder) if cfg.push_to_hub else None
    if pushed:
        print(f"export: pushed to {pushed}", flush=True)
    splits = {split: figures["examples"] for split, figures in totals.items()}
    track(cfg, ctx, folder, {"format": cfg.format, "model": plan.model, "source": plan.shards, **splits})
    return {"output": str(folder), "format": cfg.format, "model": plan.model, "shards": plan.shards,
            "splits": splits, "data": plan.counts,
            "pushed": pushed}
