"""Experiment tracking on Weights & Biases, behind a tiny interface every job shares.

``offline`` (the default) writes the run under ``<run_dir>/wandb`` for a later ``wandb sync``;
``online`` needs ``WANDB_API_KEY`` in the environment (never in a config); ``disabled`` makes every
call a no-op. Only rank 0 / the driver should create a tracker.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from selfrevision.config.schema import WandbConfig
from selfrevision.errors import ConfigError


class Tracker:
    def __init__(self, cfg: WandbConfig, run_dir: str | Path, run_name: str, config: dict[str, Any],
                 job_type: str):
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
            reinit="create_new",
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

    def summary(self, values: dict[str, Any]) -> None:
        if self.run is not None:
            self.run.summary.update(values)

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None
