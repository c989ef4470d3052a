"""Benchmark of the export job's memory: a 16K-example and a 160K-example distill run exported as ``sft``.

Each run is a synthetic distill run folder in the distill job's layout and shard schema (shards of
64 rows, the distill job's ``examples_per_batch``): 8 small scene images referenced by path, a
distinct request per row, p0 and a final plan, a four-step trace, every other row improved. Each
is exported by the job's driver (:func:`pipelines.export_job.run_export`, the job's defaults:
``rows_per_file=1000``, 100 dev examples) while :class:`~benchmarks.prepare.MemorySampler` records
the process's resident set. Reported: rows, wall time, rows per second, peak RSS (and its growth
over the RSS the process had before the export, imports included in neither run's share), the parquet
files written, and the peak's 160K/16K ratio (target <= 1.3: the export streams the shards, so
memory must not grow with the run; what grows is one split name per example id). ``scale``
multiplies the sizes (tests use a tiny one).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil

from benchmarks.distill import request, scene
from benchmarks.prepare import MemorySampler
from selfrevision.config.loader import load_config
from selfrevision.distill.records import SHARD_SCHEMA
from selfrevision.io import ShardWriter
from selfrevision.paths import conf_dir
from selfrevision.runtime import RunContext

SIZES = (16_000, 160_000)
ROWS_PER_SHARD = 64
TARGETS = {"peak_ratio": 1.3}
MODEL = "bench-model"


def _row(i: int, image: str) -> dict[str, Any]:
    p0 = f"1. Find the blocks.\n2. Pick up block {i % 97}."
    final = f"{p0}\n3. Place it where the request says (#{i})."
    steps = [{"index": k, "stage": stage, "kind": kind, "output": text, "inputs": inputs, "margin": margin}
             for k, (stage, kind, text, inputs, margin) in enumerate([
                 ("initial_plan", "generate", p0, [], None), ("critique", "generate", "A step is missing.", [0], None),
                 ("revise", "generate", final, [0, 1], None), ("verify", "score", None, [0, 2], 1.5)])]
    return {"example_id": f"ex-{i:07d}", "pair_id": f"pair-{i}", "model": MODEL, "strategy": "crv",
            "image_path": image, "request": f"{request(i)} (#{i})", "p0": p0, "final_plan": final,
            "improved": i % 2 == 0, "rounds": 1, "n_calls": 4, "prompt_tokens": 900, "completion_tokens": 120,
            "wall_time_s": 1.0, "engine_time_s": 0.8, "p0_parsed": True, "final_parsed": True, "flags": "{}",
            "trace": json.dumps(steps)}


def write_run(root: Path, n: int) -> Path:
    """A distill run folder of ``n`` finished examples (see the module docstring)."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    images = []
    for i in range(8):
        path = root / "images" / f"scene{i}.png"
        scene(i, (96, 72)).save(path)
        images.append(str(path))
    writer = ShardWriter(str(root / MODEL / "shards"), schema=SHARD_SCHEMA)
    for start in range(0, n, ROWS_PER_SHARD):
        writer.write([_row(i, images[i % 8]) for i in range(start, min(start + ROWS_PER_SHARD, n))])
    return root


def run_once(run: Path, n: int, work: Path) -> dict[str, Any]:
    from pipelines.export_job import run_export
    from selfrevision.export.config import ExportConfig

    name = f"export-{n}-{time.monotonic_ns()}"
    cfg = load_config(ExportConfig, conf_dir() / "export.yaml", [
        f"input={run}", f"output_dir={work}", f"run_name={name}", f"data.dev_size={min(100, n // 8)}",
        "wandb.mode=disabled"])
    before = psutil.Process().memory_info().rss / 2**20
    sampler = MemorySampler()
    sampler.start()
    try:
        started = time.perf_counter()
        summary = run_export(cfg, RunContext(work / name, time.time()))
        wall = time.perf_counter() - started
    finally:
        peaks = sampler.stop()
    files = sorted((Path(summary["output"]) / "data").iterdir())
    return {"examples": n, "exported": summary["splits"], "wall_s": round(wall, 2),
            "rows_per_s": round(n / wall, 1), "peak_rss_mb": peaks["driver_mb"],
            "growth_mb": round(peaks["driver_mb"] - before, 1), "files": len(files),
            "total_mb": round(sum(f.stat().st_size for f in files) / 2**20, 2)}


def run(scale: float = 1.0, reps: int = 1) -> dict[str, Any]:
    """Each size once (``reps`` is ignored: the figure is a peak, not a timing)."""
    small, large = (max(16, round(s * scale)) for s in SIZES)
    with tempfile.TemporaryDirectory(prefix="export-bench-") as tmp:
        root = Path(tmp)
        runs = {str(n): run_once(write_run(root / f"run-{n}", n), n, root / "runs") for n in (small, large)}
    ratio = round(runs[str(large)]["peak_rss_mb"] / runs[str(small)]["peak_rss_mb"], 3)
    return {"runs": runs, "figures": {"peak_ratio": ratio}, "targets": TARGETS,
            "meets_target": {"peak_ratio": ratio <= TARGETS["peak_ratio"]}}
