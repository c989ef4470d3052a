"""The ``latency`` suite through the whole distill job: Ray Data, one replica, a slow remote teacher.

The same server and lane accounting as :mod:`benchmarks.latency` (a local
OpenAI-compatible :class:`~benchmarks.latency.DelayedChatServer`, lognormal delays with
median 0.4 s, sigma 0.6, capped at 5 s; 64 request lanes; ``crv`` with ``loop.max_active`` 64), but
the examples go through :func:`pipelines.distill_job.run_distill`: read, resolve, the replica's
async actor, shards. Two contenders:

- ``job``: the job's defaults (``examples_per_batch`` 64, ``max_concurrent_batches`` 4): the
  replica holds examples of several batches and its one scheduler keeps 64 in flight;
- ``one_batch``: the replica as it was before, one Ray Data batch of 16 examples at a time
  (``examples_per_batch=16 models.0.max_concurrent_batches=1``): at most 16 of the 64 lanes can
  be busy, and each batch's tail leaves even those idle.

Steady state runs from the first request until the last example was admitted, which is when its
first call (the initial plan) went out (:class:`AdmissionLog` notes it in the replica); the rest
is ``ramp_down``.
"""

from __future__ import annotations

import csv
import tempfile
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from benchmarks.latency import CAP_S, LANES, MEDIAN_S, SIGMA, DelayedChatServer, lane_phases
from selfrevision.config.loader import load_config
from selfrevision.config.schema import ModelConfig
from selfrevision.engines import build_engine
from selfrevision.engines.base import ChatRequest, DelegatingEngine, Engine, Generation, texts_in
from selfrevision.paths import conf_dir
from selfrevision.prompts import get_prompt
from selfrevision.runtime import RunContext

EXAMPLES = 256
CONTENDERS = {"job": [], "one_batch": ["examples_per_batch=16", "models.0.max_concurrent_batches=1"]}
TARGET_BUSY = 0.85


class AdmissionLog(DelegatingEngine):
    """The job's real engine, noting in ``path`` when each example's first call (its initial plan)
    went out: that is when the replica's scheduler admitted it. Built in the replica's actor by
    :func:`logged_engine`; the driver reads the file afterwards."""

    def __init__(self, engine: Engine, path: str) -> None:
        super().__init__(engine)
        self.path = path
        self.opening = get_prompt("initial_plan").text[:80]

    def _note(self, request: ChatRequest) -> None:
        if any(t.startswith(self.opening) for t in texts_in(request.messages)):
            with open(self.path, "a") as handle:
                handle.write(f"{time.time()}\n")

    async def generate_async(self, request: ChatRequest) -> Generation:
        self._note(request)
        return await self.engine.generate_async(request)

    def generate(self, requests: Sequence[ChatRequest]) -> list[Generation]:
        for request in requests:
            self._note(request)
        return self.engine.generate(requests)


def logged_engine(path: str, model: ModelConfig) -> Engine:
    """The engine factory of the measured job (``functools.partial(logged_engine, path)``)."""
    return AdmissionLog(build_engine(model), path)


def write_pairs(folder: Path, n: int) -> Path:
    """``n`` pairs over 8 small scenes, each with its own request (distinct example ids)."""
    from benchmarks.distill import request, scene

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "requests.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image", "request"])
        for i in range(8):
            scene(i, (96, 72)).save(folder / f"scene{i}.png")
        for i in range(n):
            writer.writerow([f"scene{i % 8}.png", f"{request(i)} (#{i})"])
    return folder


def measure_job(pairs: Path, work: Path, name: str, overrides: list[str]) -> dict[str, Any]:
    """One contender: the distill job over ``pairs`` against a fresh server."""
    import ray

    from pipelines.distill_job import run_distill
    from selfrevision.distill.config import DistillConfig

    owns_ray = not ray.is_initialized()
    work.mkdir(parents=True, exist_ok=True)
    admissions = work / f"{name}-admissions.txt"
    with DelayedChatServer() as server:
        cfg = load_config(DistillConfig, conf_dir() / "distill.yaml", [
            f"input={pairs}", f"output_dir={work}", f"run_name={name}", "wandb.mode=disabled", "samples_to_log=0",
            "loop.strategy=crv", f"loop.max_active={LANES}",
            "models=[{name: teacher, engine: openai, path: delayed, num_cpus: 0.25}]",
            f"models.0.openai.base_url={server.base_url}", f"models.0.openai.max_concurrency={LANES}",
            "models.0.openai.timeout_s=60", *overrides,
        ])
        try:
            started = time.time()
            summary = run_distill(cfg, RunContext(work / name, started), partial(logged_engine, str(admissions)))
            finished = time.time()
        finally:
            if owns_ray:
                ray.shutdown()
        intervals, mean_delay = server.intervals, server.mean_delay_s
    admitted = max(float(line) for line in admissions.read_text().split())
    model = summary["models"]["teacher"]
    last_reply = max(b for _, b in intervals)
    return {
        "overrides": overrides, "examples": model["done"], "errors": model["errors"], "calls": len(intervals),
        "wall_s": round(finished - started, 3),
        **lane_phases(intervals, LANES, admitted, last_reply, mean_delay),
    }


def run(scale: float = 1.0) -> dict[str, Any]:
    """Both contenders once each over ``EXAMPLES * scale`` examples."""
    examples = max(8, round(EXAMPLES * scale))
    with tempfile.TemporaryDirectory(prefix="latency-job-") as tmp:
        pairs = write_pairs(Path(tmp) / "pairs", examples)
        report: dict[str, Any] = {
            "examples": examples, "lanes": LANES, "replicas": 1,
            "delay": {"median_s": MEDIAN_S, "sigma": SIGMA, "cap_s": CAP_S},
            **{name: measure_job(pairs, Path(tmp) / "runs", name, overrides) for name, overrides in CONTENDERS.items()},
        }
    report["steady_busy_share"] = report["job"]["steady"]["busy_share"]
    report["target_busy_share"] = TARGET_BUSY
    report["meets_target"] = bool(report["steady_busy_share"] >= TARGET_BUSY)
    report["speedup_vs_one_batch"] = round(report["one_batch"]["wall_s"] / report["job"]["wall_s"], 3)
    return report
