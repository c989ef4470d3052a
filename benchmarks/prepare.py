"""Benchmark of the prepare pipeline: images/s and peak memory at 1,000 and 10,000 images.

What runs is the whole job (:func:`pipelines.prepare_job.run_prepare`: listing, seeded selection,
cheap checks, both model stages as Ray actor pools, shard writing, resume bookkeeping) on a fake
Places365 tree this module generates: 320x240 JPEG scenes over ten paper categories, of which
10% are blurred, 5% dark and 2% corrupt. Only the model is replaced, by :class:`CannedEngine`, a
trivial local engine double that answers every filter prompt with a "keep" verdict and every goal
prompt with three requests instantly — so the figures measure the pipeline itself (decode, checks,
moving images between stages, writing), the part that must scale with the input.

Memory: a sampler thread records, every 50 ms, the resident set size (RSS) of the driver and the
summed RSS of every process of the in-process Ray instance (GCS, raylet, workers; shared object
store pages count in each process that maps them, so the total is an upper bound). Streaming
must keep both flat as the input grows: the report gives the 10K/1K ratio of the peaks (target
<= 1.3).

``scale`` multiplies both sizes (tests use a tiny scale). Each size runs in a fresh in-process Ray
instance, unless Ray is already running in the process (a test's), which is then used as it is.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import psutil

from selfrevision.config.loader import load_config
from selfrevision.config.schema import ModelConfig
from selfrevision.engines.base import ChatRequest, ChoiceScores, Engine, EngineError, Generation, texts_in
from selfrevision.paths import conf_dir
from selfrevision.prepare.config import PrepareConfig
from selfrevision.runtime import RunContext

SIZES = (1_000, 10_000)
TARGET_RATIO = 1.3
CATEGORIES = (
    "kitchen",
    "bathroom",
    "office",
    "classroom",
    "bar",
    "laundromat",
    "living_room",
    "pharmacy",
    "playroom",
    "bookstore",
)
FILTER_KEEP = '{"blurry": "ok", "darkness": "ok", "zoomed-in": "ok", "far-out": "ok", "decision": "keep"}'
GOALS = (
    '{"User_Input1": "Please clear the table.", "Steps1": "Go to the table | Pick up the plates | Put them '
    'in the sink", "Robot_Response1": "Clearing the table.", "User_Input2": "Can you close the window?", '
    '"Steps2": "Go to the window | Close it", "Robot_Response2": "Closing it.", "User_Input3": "Bring me a '
    'book.", "Steps3": "Go to the shelf | Take a book | Bring it", "Robot_Response3": "Here you are."}'
)


class CannedEngine(Engine):
    """An engine double with no model: canned paper-format replies, word-count token usage."""

    def __init__(self, model_config: ModelConfig) -> None:
        self.name = model_config.name or "canned"

    def generate(self, requests: Sequence[ChatRequest]) -> list[Generation]:
        out = []
        for request in requests:
            text = " ".join(texts_in(request.messages))
            reply = FILTER_KEEP if text.startswith("You are evaluating an image") else GOALS
            out.append(Generation(reply, len(text.split()), len(reply.split())))
        return out

    def score_choices(self, requests: Sequence[ChatRequest], choices: Sequence[str]) -> list[ChoiceScores]:
        raise EngineError("CannedEngine only generates")


def write_dataset(root: Path, n: int) -> Path:
    """A Places365 tree of ``n`` images (a few distinct files, repeated: decoding cost is what counts)."""
    from PIL import ImageEnhance, ImageFilter

    base = [_scene(seed) for seed in range(8)]
    sharp = [_jpeg(img) for img in base]
    blurred = [_jpeg(img.filter(ImageFilter.GaussianBlur(6))) for img in base[:2]]
    dark = [_jpeg(ImageEnhance.Brightness(img).enhance(0.06)) for img in base[:2]]
    corrupt = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 8
    root.mkdir(parents=True, exist_ok=True)
    (root / "categories_places365.txt").write_text(
        "".join(f"/{c[0]}/{c} {i}\n" for i, c in enumerate(CATEGORIES))
    )
    for i in range(n):
        name = CATEGORIES[i % len(CATEGORIES)]
        folder = root / "data_large" / name[0] / name
        folder.mkdir(parents=True, exist_ok=True)
        slot = (i * 37) % 100  # spreads the 17% problem files evenly over any prefix of the set
        data = (
            corrupt
            if slot < 2
            else dark[i % 2]
            if slot < 7
            else blurred[i % 2]
            if slot < 17
            else sharp[i % len(sharp)]
        )
        (folder / f"{i:08d}.jpg").write_bytes(data)
    return root


def _scene(seed: int):
    import numpy as np
    from PIL import Image, ImageDraw

    rng = np.random.default_rng(seed)
    image = Image.new("RGB", (320, 240), (200, 190, 175))
    draw = ImageDraw.Draw(image)
    for _ in range(8):
        x, y = rng.integers(0, 280), rng.integers(0, 200)
        draw.rectangle(
            [int(x), int(y), int(x) + 40, int(y) + 30], fill=tuple(int(c) for c in rng.integers(30, 230, 3))
        )
    noise = rng.normal(0, 6, (240, 320, 3))
    return Image.fromarray(np.clip(np.asarray(image, dtype=float) + noise, 0, 255).astype("uint8"))


def _jpeg(image) -> bytes:
    import io

    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=90)
    return buffer.getvalue()


class MemorySampler(threading.Thread):
    """Peak RSS of this process (the driver) and of all its descendant processes (the Ray instance).

    RSS is read every ``interval_s``; the list of descendants only every ``relist_s``, as listing
    them reads every process of the machine (psutil's parent map): at every sample that cost the
    measured job a tenth of a core on a busy machine.
    """

    def __init__(self, interval_s: float = 0.05, relist_s: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.interval_s = interval_s
        self.relist_s = relist_s
        self.driver = self.workers = self.total = self.processes = 0
        self._stop_event = threading.Event()
        self._me = psutil.Process()

    def run(self) -> None:
        children: list[psutil.Process] = []
        listed = float("-inf")
        while not self._stop_event.is_set():
            if time.monotonic() - listed >= self.relist_s:
                children, listed = self._me.children(recursive=True), time.monotonic()
                self.processes = max(self.processes, len(children))
            driver = self._me.memory_info().rss
            workers = 0
            for child in children:
                try:
                    workers += child.memory_info().rss
                except psutil.Error:  # a worker that exited between listing and reading
                    continue
            self.driver, self.workers = max(self.driver, driver), max(self.workers, workers)
            self.total = max(self.total, driver + workers)
            self._stop_event.wait(self.interval_s)

    def stop(self) -> dict[str, float]:
        """Stop sampling; the peaks in MB, and the most Ray processes seen at once."""
        self._stop_event.set()
        self.join()
        mb = 1024 * 1024
        return {
            "driver_mb": round(self.driver / mb, 1),
            "ray_processes_mb": round(self.workers / mb, 1),
            "total_mb": round(self.total / mb, 1),
            "ray_process_count": self.processes,
        }


def run_once(images: Path, n: int, work: Path) -> dict[str, Any]:
    import ray

    from pipelines.prepare_job import run_prepare

    run_dir = work / f"run-{n}-{time.monotonic_ns()}"
    run_dir.mkdir(parents=True)
    cfg = load_config(
        PrepareConfig,
        conf_dir() / "prepare.yaml",
        [
            f"input={images}",
            f"output_dir={work}",
            f"run_name={run_dir.name}",
            "select.categories=all",
            "select.per_category=null",
            "wandb.mode=disabled",
            "progress=false",
            "models.0.name=canned",
            "models.0.num_cpus=0.25",
            "models.0.batch_size=32",
            "checks.batch_size=32",
        ],
    )
    owns_ray = not ray.is_initialized()
    sampler = MemorySampler()
    sampler.start()
    try:
        started = time.perf_counter()
        summary = run_prepare(cfg, RunContext(run_dir, time.time()), engine_factory=CannedEngine)
        wall = time.perf_counter() - started
    finally:
        peaks = sampler.stop()
        if owns_ray:
            ray.shutdown()
    totals = summary["totals"]
    return {
        "images": n,
        "wall_s": round(wall, 3),
        "images_per_s": round(n / wall, 1),
        "peak_rss": peaks,
        "kept": totals["kept"],
        "filtered": totals["filtered"],
        "errors": totals["errors"],
        "pairs": totals["pairs"],
    }


def run(scale: float = 1.0, reps: int = 1) -> dict[str, Any]:
    sizes = [max(10, int(round(s * scale))) for s in SIZES]
    report: dict[str, Any] = {
        "engine": "CannedEngine: no model, canned replies (measures the pipeline: checks, stages, writing)",
        "cpus": os.cpu_count(),
        "reps": reps,
        "sizes": {},
    }
    with tempfile.TemporaryDirectory(prefix="prepare-bench-") as tmp:
        for n in sizes:
            images = write_dataset(Path(tmp) / f"places-{n}", n)
            runs = [run_once(images, n, Path(tmp) / "runs") for _ in range(max(1, reps))]
            report["sizes"][str(n)] = {
                "images_per_s": statistics.median(r["images_per_s"] for r in runs),
                "wall_s": statistics.median(r["wall_s"] for r in runs),
                "peak": {k: max(r["peak_rss"][k] for r in runs) for k in runs[0]["peak_rss"]},
                "outcome": {k: runs[-1][k] for k in ("kept", "filtered", "errors", "pairs")},
            }
    small, large = (report["sizes"][str(n)]["peak"] for n in sizes)
    report["peak_ratio_large_to_small"] = {k: round(large[k] / small[k], 3) for k in small}
    report["target_ratio"] = TARGET_RATIO
    report["meets_target"] = report["peak_ratio_large_to_small"]["total_mb"] <= TARGET_RATIO
    return report
