"""Experiment tracking on Weights & Biases, behind a tiny interface every job shares.

``offline`` (the default) writes the run under ``<run_dir>/wandb`` for a later ``wandb sync``;
``online`` needs ``WANDB_API_KEY`` in the environment (never in a config); ``disabled`` makes every
call a no-op. Only rank 0 / the driver should create a tracker.

Lineage (W&B's artifact graph: distilled data -> checkpoint -> evaluation) is built here and only
here, so that producer and consumer build the same artifact and W&B sees one version: distill logs
each model's shard folder as a ``dataset`` artifact (:meth:`Tracker.log_dataset`), export logs the
data set it wrote as one too (named :func:`export_artifact_name`, a name its dataset card records),
train uses what it read (:meth:`Tracker.use_dataset`) and logs the exported checkpoint as a
``model`` artifact (:meth:`Tracker.log_model`), evaluate uses the checkpoints it judged
(:meth:`Tracker.use_model`). An artifact's name comes from what both ends know (the shard folder's
run and model; the name an export's card records; the train run's name, which every checkpoint's
``selfrevision.json`` records), its version from its contents. A small local folder is uploaded;
an object-store one or one over :data:`UPLOAD_LIMIT_BYTES` is a reference (its objects' ETags, or
for a large local one its file paths, not its bytes).
Checkpoints are always references.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from selfrevision.config.schema import WandbConfig
from selfrevision.errors import ConfigError
from selfrevision.io.filesystems import is_remote
from selfrevision.slugs import slug

# A local shard folder above this size is logged as a reference to its files, not uploaded.
UPLOAD_LIMIT_BYTES = 256 << 20
ARTIFACT_NAME_UNSAFE = r"[^A-Za-z0-9_.-]+"


def dataset_artifact_name(shards: str) -> str:
    """``distill-<run>-<model>`` for ``.../<run>/<model>/shards`` (the layout of a distill run)."""
    parts = [p for p in shards.rstrip("/").split("/") if p]
    named = parts[-3:-1] if parts[-1] == "shards" else parts[-2:]
    return slug("-".join(["distill", *named]), ARTIFACT_NAME_UNSAFE)[:128]


def export_artifact_name(run_name: str) -> str:
    """The data set the export run ``run_name`` wrote."""
    return slug(f"export-{run_name}", ARTIFACT_NAME_UNSAFE)[:128]


def model_artifact_name(run_name: str) -> str:
    """The exported checkpoint of the train run ``run_name``."""
    return slug(f"model-{run_name}", ARTIFACT_NAME_UNSAFE)[:128]


def _folder_bytes(path: str) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


class Tracker:
    def __init__(self, cfg: WandbConfig, run_dir: str | Path, run_name: str, config: dict[str, Any],
                 job_type: str, run_id: str | None = None):
        """``run_id``: write to that W&B run (resumed if it exists), e.g. the driver adding to the run a
        training worker made; passed to ``wandb.init`` itself, because W&B reads ``WANDB_RUN_ID`` from
        the environment only once per process."""
        self.run = None
        if cfg.mode == "disabled":
            return
        if cfg.mode == "online" and not os.environ.get("WANDB_API_KEY"):
            raise ConfigError("wandb.mode=online needs WANDB_API_KEY in the environment "
                              "(or use wandb.mode=offline / disabled)")
        import wandb

        os.environ.setdefault("WANDB_SILENT", "true")
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        self._wandb = wandb
        self.run = wandb.init(
            mode=cfg.mode, project=cfg.project, entity=cfg.entity, name=f"{job_type}-{run_name}",
            group=run_name, job_type=job_type, tags=cfg.tags, dir=str(run_dir), config=config,
            settings=wandb.Settings(console="off", x_disable_stats=True, save_code=False),
            reinit="create_new", id=run_id, resume="allow" if run_id else None,
        )

    @property
    def enabled(self) -> bool:
        return self.run is not None

    def log(self, metrics: dict[str, Any], step: int | None = None) -> None:
        if self.run is not None:
            self.run.log(metrics, step=step)

    def log_table(self, key: str, columns: list[str], rows: list[list[Any]]) -> None:
        """A results table; PIL images in cells become W&B images.

        Offline runs store images inside tables only as the word "Image" (wandb issue #4611), so
        the images are also logged as ``<key>/images``, captioned by the row's first text cell.
        """
        if self.run is None:
            return
        from PIL import Image

        data = [[self._wandb.Image(c) if isinstance(c, Image.Image) else c for c in row] for row in rows]
        images = [
            self._wandb.Image(c, caption=next((str(v) for v in row if isinstance(v, str)), None))
            for row in rows for c in row if isinstance(c, Image.Image)
        ]
        payload: dict[str, Any] = {key: self._wandb.Table(columns=columns, data=data)}
        if images:
            payload[f"{key}/images"] = images
        self.run.log(payload)

    def log_histogram(self, key: str, values: list[float]) -> None:
        if self.run is not None and values:
            self.run.log({key: self._wandb.Histogram(values)})

    def _dataset_artifact(self, shards: str, metadata: dict[str, Any] | None = None, name: str | None = None):
        artifact = self._wandb.Artifact(name or dataset_artifact_name(shards), type="dataset", metadata=metadata)
        local = shards.removeprefix("file://")
        if is_remote(shards):
            artifact.add_reference(shards)
        elif _folder_bytes(local) > UPLOAD_LIMIT_BYTES:
            artifact.add_reference(Path(local).resolve().as_uri(), checksum=False)
        else:
            artifact.add_dir(local)
        return artifact

    def _model_artifact(self, checkpoint: str, run_name: str, metadata: dict[str, Any] | None = None):
        artifact = self._wandb.Artifact(model_artifact_name(run_name), type="model", metadata=metadata)
        local = checkpoint.removeprefix("file://")
        artifact.add_reference(checkpoint if is_remote(checkpoint) else Path(local).resolve().as_uri())
        return artifact

    def _use(self, artifact) -> None:
        """Mark ``artifact`` an input of this run. wandb refuses ``use_artifact`` offline; what its online
        call sends for a new artifact object (the artifact, flagged to be used once committed) is what
        an offline run records instead, and ``wandb sync`` replays it."""
        if self.run.offline:
            self.run._log_artifact(artifact, is_user_created=True, use_after_commit=True)
        else:
            self.run.use_artifact(artifact)

    def _record(self, what: str, uri: str, record: Callable[[], None]) -> None:
        """Lineage is bookkeeping: a store wandb cannot reference (its SDK missing, no credentials) costs a
        warning, never the job that has done its work."""
        if self.run is None:
            return
        try:
            record()
        except Exception as exc:  # any failure of wandb's storage handlers
            print(f"wandb: warning: {what} {uri} not recorded: {type(exc).__name__}: {exc}", flush=True)

    def log_dataset(self, shards: str, metadata: dict[str, Any] | None = None, name: str | None = None) -> None:
        """A distill model's shard folder (or, with its ``name``, an exported data set), as this run's output."""
        self._record("dataset", shards,
                     lambda: self.run.log_artifact(self._dataset_artifact(shards, metadata, name)))

    def use_dataset(self, shards: str, name: str | None = None) -> None:
        """The shard folder (or the exported data set ``name``) this run trains on, as its input."""
        self._record("dataset", shards, lambda: self._use(self._dataset_artifact(shards, name=name)))

    def log_model(self, checkpoint: str, run_name: str, metadata: dict[str, Any] | None = None) -> None:
        """The train run's exported checkpoint, as this run's output."""
        self._record("model", checkpoint,
                     lambda: self.run.log_artifact(self._model_artifact(checkpoint, run_name, metadata)))

    def use_model(self, checkpoint: str, run_name: str) -> None:
        """A checkpoint of the train run ``run_name`` that this run evaluates, as its input."""
        self._record("model", checkpoint, lambda: self._use(self._model_artifact(checkpoint, run_name)))

    def summary(self, values: dict[str, Any]) -> None:
        if self.run is not None:
            self.run.summary.update(values)

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None
