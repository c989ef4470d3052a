"""Side-by-side measurement: run contenders alternately, several times, report medians and ratios."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from typing import Any


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def alternate(contenders: dict[str, Callable[[], Any]], reps: int) -> dict[str, dict[str, Any]]:
    """Run each contender ``reps`` times in the order A B A B ...; returns per-contender wall times
    (seconds), their median, and the last result (for output comparisons)."""
    out: dict[str, dict[str, Any]] = {name: {"times_s": [], "result": None} for name in contenders}
    for _ in range(max(1, reps)):
        for name, fn in contenders.items():
            seconds, result = timed(fn)
            out[name]["times_s"].append(round(seconds, 4))
            out[name]["result"] = result
    for record in out.values():
        record["median_s"] = statistics.median(record["times_s"])
    return out


def throughput_ratio(fast: dict[str, Any], slow: dict[str, Any], items: int) -> dict[str, float]:
    """Items/s of both contenders (medians) and their ratio ``fast / slow``."""
    fast_rate = items / fast["median_s"]
    slow_rate = items / slow["median_s"]
    return {"fast_per_s": round(fast_rate, 4), "slow_per_s": round(slow_rate, 4),
            "ratio": round(fast_rate / slow_rate, 3)}


def machine_info() -> dict[str, Any]:
    import os

    import torch

    info = {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "torch": torch.__version__, "cuda": torch.cuda.is_available()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    for package in ("transformers", "ray", "vllm"):
        try:
            info[package] = __import__(package).__version__
        except Exception:  # an optional package that is not installed here
            info[package] = None
    return info
