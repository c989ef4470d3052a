"""The train run's report: training and dev loss curves per learning rate, and the chosen checkpoint.

The curves come from what the job leaves in checkpoint storage: every Ray Train checkpoint of a
rate (``<storage>/lr-<rate>/checkpoint_*/checkpoint/``, the layout of Ray's
``RayTrainReportCallback``) holds the Hugging Face ``trainer_state.json``, whose ``log_history``
lists every logged ``loss`` and ``eval_loss`` up to that step; the entries of all of a rate's
checkpoints are merged by step (a resumed run's later checkpoints extend the earlier ones).
Storage is ``summary.json``'s ``best_checkpoint`` parent when it was exported there, else
``<run_dir>/checkpoints``.
"""

from __future__ import annotations

import json
import posixpath
from typing import Any

from selfrevision.report import page
from selfrevision.report.rundir import RunDir


def _storage(run: RunDir, summary: dict[str, Any]) -> RunDir | None:
    for candidate in (run.uri("checkpoints"), posixpath.dirname(str(summary.get("best_checkpoint") or "").rstrip("/"))):
        storage = RunDir(candidate) if candidate else None
        if storage and storage.is_dir():
            return storage
    return None


def curves(storage: RunDir) -> dict[str, dict[str, dict[int, float]]]:
    """``{trial: {"loss": {step: value}, "eval_loss": {step: value}}}`` from the trainer states."""
    out: dict[str, dict[str, dict[int, float]]] = {}
    for trial in storage.subdirs():
        if not trial.startswith("lr-"):
            continue
        merged: dict[str, dict[int, float]] = {"loss": {}, "eval_loss": {}}
        for info in storage.files(trial, recursive=True):
            if info.base_name != "trainer_state.json":
                continue
            with storage.fs.open_input_stream(info.path) as handle:
                state = json.loads(handle.read())
            for entry in state.get("log_history", []):
                for metric in merged:
                    if metric in entry and "step" in entry:
                        merged[metric][int(entry["step"])] = float(entry[metric])
        out[trial] = merged
    return out


def build(run: RunDir, summary: dict[str, Any], cards_per_group: int = page.DEFAULT_CARDS_PER_GROUP) -> str:
    del cards_per_group  # a train report has no cards
    storage = _storage(run, summary)
    found = curves(storage) if storage else {}
    loss = {t: sorted(c["loss"].items()) for t, c in found.items() if c["loss"]}
    dev = {t: sorted(c["eval_loss"].items()) for t, c in found.items() if c["eval_loss"]}
    trials = summary.get("trials") or []
    trial_rows = [(f"lr-{t['learning_rate']:g}", t.get("best_dev_loss"), t.get("first_loss"), t.get("last_loss"),
                   t.get("steps"), t.get("tokens_per_s"), t.get("ray_checkpoint")) for t in trials]
    chosen = {k: summary.get(k) for k in ("best_checkpoint", "best_learning_rate", "best_dev_loss", "steps",
                                          "train_tokens", "tokens_per_s", "train_time_s", "workers", "use_gpu")}
    note = (f"curves from {storage.location}" if storage else
            "no checkpoint storage found beside the run (curves need its trainer_state.json files)")
    sections = [
        page.section("Chosen checkpoint", page.key_values(chosen)
                     + page.table(["trial", "best dev loss", "first loss", "last loss", "steps", "tokens/s",
                                   "checkpoint"], trial_rows)),
        page.section("Loss curves", page.charts(
            page.chart("training loss", page.line_chart(loss, x_label="step", y_label="loss")),
            page.chart("dev loss", page.line_chart(dev, x_label="step", y_label="dev loss"))), note),
    ]
    subtitle = f"train · {run.location} · status {summary.get('status', '?')}"
    return page.render_page("Train run report", subtitle, sections)
