"""``report.html``: one self-contained page per run directory, for every job.

:func:`write_report` reads a finished run's folder (local or an object store), picks the report
by the run's kind and writes ``<run_dir>/report.html`` atomically. ``selfrevision.runtime.run_job``
calls it after ``summary.json``; ``python -m selfrevision.report RUN_DIR`` rebuilds it.

The kind comes from ``summary.json`` (``job``, and for the evaluate job its ``suite``); a run
without a summary is recognised by what it holds. The page skeleton all kinds share is
:mod:`selfrevision.report.page`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from selfrevision.io import write_text_atomic
from selfrevision.io.filesystems import join_uri
from selfrevision.report.rundir import RunDir

KINDS = ("distill", "prepare", "train", "evaluate", "embodied")


def detect_kind(run: RunDir, summary: dict[str, Any]) -> str | None:
    job = summary.get("job")
    if job == "evaluate" or run.exists("results.json") or run.exists("embodied.json"):
        return "embodied" if summary.get("suite") == "embodied" or run.exists("embodied.json") else "evaluate"
    if job in KINDS:
        return job
    if run.is_dir("decisions"):
        return "prepare"
    if run.is_dir("checkpoints"):
        return "train"
    if any(run.is_dir(name, "shards") for name in run.subdirs()):
        return "distill"
    return None


def _builder(kind: str) -> Callable[..., str]:
    # Imported per kind: a prepare report never loads the judge's tables, and so on.
    if kind == "distill":
        from selfrevision.report.distill import build
    elif kind == "prepare":
        from selfrevision.report.prepare import build
    elif kind == "train":
        from selfrevision.report.train import build
    elif kind == "evaluate":
        from selfrevision.report.evaluate import build
    else:
        from selfrevision.report.embodied import build
    return build


def render_report(location: str, **options: Any) -> str:
    """The report's HTML for the run at ``location``; ValueError when it is no run directory."""
    run = RunDir(location)
    if not run.is_dir():
        raise ValueError(f"{location!r} is not a folder")
    summary = run.json("summary.json") or {}
    kind = detect_kind(run, summary)
    if kind is None:
        raise ValueError(f"{location!r} holds no run of a known job (no summary.json with a 'job' key, "
                         "no shards, decisions, checkpoints or results)")
    return _builder(kind)(run, summary, **options)


def write_report(location: str, **options: Any) -> str:
    """Write ``<location>/report.html``; returns its path or URI."""
    html = render_report(location, **options)
    target = join_uri(location, "report.html")
    write_text_atomic(target, html)
    return target
