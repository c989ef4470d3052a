"""Benchmark of the platform's own cost at scale: the distill and prepare jobs with an instant engine.

What runs is each whole job (:func:`pipelines.distill_job.run_distill` over 16,000 and 160,000
generated examples, :func:`pipelines.prepare_job.run_prepare` over 160,000 generated images) with
the model replaced by :class:`InstantEngine`, a benchmark double that answers every prompt at once
with a reply that parses (a plan, a critique, "Yes" to verify, the filter's keep verdict, three
goals). So every figure is the platform's own cost: reading, ids, decoding, the loop's prompts and
parsing, the async actor, rows, shards, the driver's bookkeeping. Reported:

- ``items_per_s`` through Ray Data (the job's wall time, from the call to its summary);
- peak RSS of the driver and of all Ray processes at 16K and 160K (the prepare suite's
  :class:`~benchmarks.prepare.MemorySampler`) and their 160K/16K ratio (target <= 1.3:
  the jobs stream, so memory must not grow with the input);
- the number and total size of the shards written;
- ``resume_scan_s``: :func:`selfrevision.io.scan_done_ids` over the 160K run's shards, what a
  resumed run reads before anything else (target < 10 s).

Inputs: a few distinct small images, referenced by many rows with distinct requests (every example
id differs; decoding cost is per row, as in a real run). ``scale`` multiplies the sizes (tests use
a tiny one). Each run gets a fresh in-process Ray instance unless one is running (a test's).
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from benchmarks.prepare import FILTER_KEEP, GOALS, MemorySampler, write_dataset
from selfrevision.config.loader import load_config
from selfrevision.config.schema import ModelConfig
from selfrevision.engines.base import ChatRequest, ChoiceScores, Engine, EngineError, Generation, texts_in
from selfrevision.paths import conf_dir
from selfrevision.runtime import RunContext

DISTILL_SIZES = (16_000, 160_000)
PREPARE_SIZE = 160_000
TARGETS = {"distill_examples_per_s": 1000.0, "prepare_images_per_s": 257.0, "peak_ratio": 1.3,
           "resume_scan_s": 10.0}
PLAN = "<critic>The plan misses a step.</critic><plan>1. Go to the table.\n2. Pick up the cup.</plan>"


class InstantEngine(Engine):
    """A benchmark double: no model, an instant reply that parses for every prompt the jobs send."""

    def __init__(self, model_config: ModelConfig) -> None:
        self.name = model_config.name or "instant"

    @staticmethod
    def reply(request: ChatRequest) -> Generation:
        text = " ".join(texts_in(request.messages))
        if text.startswith("You are evaluating an image"):
            answer = FILTER_KEEP
        elif "User_Input1" in text:
            answer = GOALS
        elif "Plan 2" in text:
            answer = "Yes"
        else:
            answer = PLAN
        return Generation(answer, len(text) // 4, len(answer) // 4)

    def generate(self, requests: Sequence[ChatRequest]) -> list[Generation]:
        return [self.reply(r) for r in requests]

    async def generate_async(self, request: ChatRequest) -> Generation:
        return self.reply(request)  # no thread hop: the double must cost nothing

    def score_choices(self, requests: Sequence[ChatRequest], choices: Sequence[str]) -> list[ChoiceScores]:
        raise EngineError("InstantEngine only generates")


def write_pairs(root: Path, n: int, files: int = 16) -> Path:
    """``n`` distill pairs as ``files`` parquet files: 8 small scenes, a distinct request per row."""
    from benchmarks.distill import request, scene

    root.mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(8):
        path = root / f"scene{i}.png"
        scene(i, (96, 72)).save(path)
        images.append(str(path))
    per_file = -(-n // files)
    for f, start in enumerate(range(0, n, per_file)):
        ids = range(start, min(start + per_file, n))
        pq.write_table(pa.table({"image_path": [images[i % 8] for i in ids],
                                 "request": [f"{request(i)} (#{i})" for i in ids]}), root / f"pairs-{f:03d}.parquet")
    return root


def _shards(folder: str) -> dict[str, Any]:
    from selfrevision.io import list_shards

    paths = list_shards(folder)
    sizes = [os.path.getsize(p) for p in paths]
    return {"count": len(paths), "total_mb": round(sum(sizes) / 2**20, 2),
            "mean_kb": round(sum(sizes) / max(len(sizes), 1) / 1024, 1)}


def _measured(run, *args) -> tuple[float, dict, dict[str, Any]]:
    import ray

    owns_ray = not ray.is_initialized()
    sampler = MemorySampler()
    sampler.start()
    try:
        started = time.perf_counter()
        summary = run(*args)
        wall = time.perf_counter() - started
    finally:
        peaks = sampler.stop()
        if owns_ray:
            ray.shutdown()
    return wall, peaks, summary


def run_distill_once(pairs: Path, n: int, work: Path) -> dict[str, Any]:
    """The distill job over the ``n`` pairs in ``pairs``, with the job's defaults but the model."""
    from pipelines.distill_job import run_distill
    from selfrevision.distill.config import DistillConfig
    from selfrevision.io import scan_done_ids

    name = f"distill-{n}-{time.monotonic_ns()}"
    cfg = load_config(DistillConfig, conf_dir() / "distill.yaml", [
        f"input={pairs}", f"output_dir={work}", f"run_name={name}", "wandb.mode=disabled", "samples_to_log=0",
        "models=[{name: instant, num_cpus: 1}]",
        "log_every_s=60",
    ])
    wall, peaks, summary = _measured(run_distill, cfg, RunContext(work / name, time.time()), InstantEngine)
    shards = str(work / name / "instant" / "shards")
    model = summary["models"]["instant"]
    started = time.perf_counter()
    done = scan_done_ids(shards)
    scan = time.perf_counter() - started
    return {"examples": n, "wall_s": round(wall, 2), "items_per_s": round(n / wall, 1), "peak_rss": peaks,
            "done": model["done"], "errors": model["errors"], "calls_per_example": model["calls_per_example"],
            "shards": _shards(shards), "resume_scan_s": round(scan, 3), "resume_ids": len(done)}


def run_prepare_once(images: Path, n: int, work: Path) -> dict[str, Any]:
    from pipelines.prepare_job import run_prepare
    from selfrevision.prepare.config import PrepareConfig

    name = f"prepare-{n}-{time.monotonic_ns()}"
    cfg = load_config(PrepareConfig, conf_dir() / "prepare.yaml", [
        f"input={images}", f"output_dir={work}", f"run_name={name}", "select.categories=all",
        "select.per_category=null", "wandb.mode=disabled", "progress=false", "models.0.name=instant",
        "models.0.num_cpus=0.25", "models.0.batch_size=64", "checks.batch_size=64",
    ])
    wall, peaks, summary = _measured(run_prepare, cfg, RunContext(work / name, time.time()), InstantEngine)
    totals = summary["totals"]
    return {"images": n, "wall_s": round(wall, 2), "items_per_s": round(n / wall, 1), "peak_rss": peaks,
            **{k: totals[k] for k in ("kept", "filtered", "errors", "pairs")},
            "shards": {kind: _shards(str(work / name / kind)) for kind in ("decisions", "pairs")}}


def run(scale: float = 1.0, reps: int = 1) -> dict[str, Any]:
    """Both jobs once per size (``reps`` is ignored: a 160K run is minutes of the machine)."""
    small, large = (max(20, round(s * scale)) for s in DISTILL_SIZES)
    with tempfile.TemporaryDirectory(prefix="overhead-bench-") as tmp:
        root = Path(tmp)
        # One input per size, without ``limit=``: the job counts a plain parquet input from its metadata.
        distill = {str(n): run_distill_once(write_pairs(root / f"pairs-{n}", n), n, root / "runs")
                   for n in (small, large)}
        n_images = max(20, round(PREPARE_SIZE * scale))
        prepare = run_prepare_once(write_dataset(root / "places", n_images), n_images, root / "runs")
    lo, hi = distill[str(small)]["peak_rss"], distill[str(large)]["peak_rss"]
    ratio = {k: round(hi[k] / lo[k], 3) for k in ("driver_mb", "ray_processes_mb", "total_mb")}
    figures = {"distill_examples_per_s": distill[str(large)]["items_per_s"],
               "prepare_images_per_s": prepare["items_per_s"], "peak_ratio": ratio["total_mb"],
               "resume_scan_s": distill[str(large)]["resume_scan_s"]}
    meets = {k: (v <= TARGETS[k] if k in ("peak_ratio", "resume_scan_s") else v >= TARGETS[k])
             for k, v in figures.items()}
    return {"engine": "InstantEngine: no model, instant parseable replies (measures the platform itself)",
            "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0], "distill": distill, "prepare": prepare,
            "distill_peak_ratio_large_to_small": ratio, "figures": figures, "targets": TARGETS, "meets_target": meets}
