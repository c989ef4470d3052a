"""Benchmark of ``openai.mode: batch`` against ``sync``: prepare over 1,000 images, cost and wall time.

The whole prepare job (:func:`pipelines.prepare_job.run_prepare`) runs twice on the same generated
Places365 tree (:func:`benchmarks.prepare.write_dataset`: 17% of the images fail the cheap checks),
once per mode, alternating, against one local server: the tests' files-and-batches fake
(``tests/fakes/openai_batch_server.py``, so this suite runs from a source checkout), which answers
instantly with the paper's formats (:data:`benchmarks.prepare.FILTER_KEEP`, :data:`~benchmarks.prepare.GOALS`)
and counts tokens by words. Cost is the job's own ``cost_usd`` at GPT-4o's list price (a batch's
requests at :data:`selfrevision.cost.BATCH_DISCOUNT` of it).

What the wall times mean: the local server runs a batch at the first look after it was submitted,
so the batch row measures what the batch path adds on the client (gathering a replica's images,
writing and uploading JSONL, polling every ``POLL_S``, downloading, matching back); OpenAI itself
takes minutes to hours (24 h at most) to run a real batch, which no local figure shows.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.harness import alternate
from benchmarks.prepare import FILTER_KEEP, GOALS, write_dataset
from selfrevision.config.loader import load_config
from selfrevision.paths import conf_dir
from selfrevision.prepare.config import PrepareConfig
from selfrevision.runtime import RunContext

IMAGES = 1_000
POLL_S = 0.2
COLLECT_S = 0.5
BATCH_SIZE = 250  # images per actor call: a replica's batch of them is one Batch API job


def _fake_server():
    """The tests' fake (a source checkout's ``tests/``, importable from the repository root)."""
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:
        sys.path.append(root)
    from tests.fakes.openai_batch_server import FakeBatchServer

    return FakeBatchServer(lambda request: FILTER_KEEP if "You are evaluating" in " ".join(request.texts()) else GOALS)


def run_mode(mode: str, images: Path, work: Path, base_url: str) -> dict[str, Any]:
    """One prepare run in ``mode``; what it decided, its cost and its calls."""
    from pipelines.prepare_job import run_prepare

    run_dir = work / f"{mode}-{time.monotonic_ns()}"
    run_dir.mkdir(parents=True)
    cfg = load_config(PrepareConfig, conf_dir() / "prepare.yaml", [
        f"input={images}", f"output_dir={work}", f"run_name={run_dir.name}", "select.categories=all",
        "select.per_category=null", "wandb.mode=disabled", "progress=false", "models.0.num_cpus=0.25",
        f"models.0.batch_size={BATCH_SIZE}", "checks.batch_size=50", f"models.0.openai.base_url={base_url}",
        f"models.0.openai.mode={mode}", f"models.0.openai.batch_poll_s={POLL_S}",
        f"models.0.openai.batch_collect_s={COLLECT_S}",
    ])
    summary = run_prepare(cfg, RunContext(run_dir, time.time()))
    totals = summary["totals"]
    return {"cost_usd": summary["cost_usd"], "kept": totals["kept"], "filtered": totals["filtered"],
            "errors": totals["errors"], "pairs": totals["pairs"],
            "calls": sum(u["calls"] for u in totals["usage"].values())}


def run(scale: float = 1.0, reps: int = 1) -> dict[str, Any]:
    import ray

    n = max(10, int(round(IMAGES * scale)))
    owns_ray = not ray.is_initialized()
    with tempfile.TemporaryDirectory(prefix="batch-bench-") as tmp, _fake_server() as server:
        images = write_dataset(Path(tmp) / "places", n)
        try:
            timings = alternate({mode: lambda mode=mode: run_mode(mode, images, Path(tmp) / "runs", server.base_url)
                                 for mode in ("sync", "batch")}, reps)
        finally:
            if owns_ray:
                ray.shutdown()
        batches = len(server.batches)
    modes = {mode: {"wall_s": t["median_s"], "times_s": t["times_s"], **t["result"]} for mode, t in timings.items()}
    sync, batch = modes["sync"]["cost_usd"], modes["batch"]["cost_usd"]
    return {
        "images": n,
        "server": "tests/fakes/openai_batch_server.py on 127.0.0.1 (instant replies; a batch runs at its first poll)",
        "modes": modes,
        "batches_created": batches,
        "batch_cost_ratio": round(batch / sync, 4) if sync else None,
        "batch_wall_ratio": round(modes["batch"]["wall_s"] / modes["sync"]["wall_s"], 3),
    }
