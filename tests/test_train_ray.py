"""The train job end to end: 2 Ray Train workers (gloo) on CPU, with DeepSpeed ZeRO-2, ZeRO-3 or plain
DDP, then the engine.

The ZeRO-2 runs train the tiny model on a few distilled plans until the loss has fallen by more than
half, and the exported checkpoint must load in the transformers engine and generate. The Qwen run
is also the resume test: its job is killed after the first checkpoint and rerun. The ZeRO-3 run is
also the learning-rate sweep (the export is the rate with the lowest dev loss, tensor for tensor);
the DDP run has no DeepSpeed at all and is ``python jobs/train.py`` on its own Ray with an empty model cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_train_data import COLOURS, write_distill_run

from pipelines.train_job import run_train
from selfrevision.config import ModelConfig, load_config
from selfrevision.engines import ChatRequest, SamplingParams, build_engine, image_part, user_message
from selfrevision.environment import scoped_environ
from selfrevision.io.faults import PAUSE_DIR_ENV, PAUSE_ENV, arm, disarm, paused_pids
from selfrevision.paths import REPO_ROOT, conf_dir
from selfrevision.runtime import run_job, start_local_ray
from selfrevision.train.config import TrainConfig
from selfrevision.train.records import read_metadata
from tests.support.jobs import run_job_process
from tests.support.wandb_records import records

pytestmark = pytest.mark.slow

# Few rows, a high learning rate and no warmup: a random-weight model learns them within 12 steps.
FAST = ["optim.learning_rates=[0.004]", "optim.warmup_ratio=0", "optim.per_device_batch_size=2",
        "optim.gradient_accumulation_steps=1", "optim.gradient_checkpointing=false", "optim.logging_steps=1",
        "optim.deepspeed=zero2", "data.dev_size=2", "scaling.num_workers=2", "scaling.cpus_per_worker=0.5",
        "wandb.mode=disabled"]


@pytest.fixture(scope="module")
def ray_local(tmp_path_factory):
    """This module's local Ray; yields the pause folder its workers know (see :mod:`selfrevision.io.faults`).

    A job joining it cannot set its workers' environment, so every worker inherits the ``checkpoint``
    pause point from here, disarmed: a test arms it for its own run.
    """
    import ray

    pauses = tmp_path_factory.mktemp("pauses")
    disarm(pauses, "checkpoint")
    with scoped_environ({PAUSE_ENV: "checkpoint", PAUSE_DIR_ENV: str(pauses)}):  # the raylet's, so its workers'
        start_local_ray(2)
    yield pauses
    ray.shutdown()


def test_the_readme_recipe_is_the_train_jobs_default(tmp_path):
    """The defaults docs/train.md states, as a bare ``python jobs/train.py input=...``
    resolves them (``conf/train.yaml`` over the schema)."""
    cfg = load_config(TrainConfig, conf_dir() / "train.yaml", [f"input={tmp_path}"])
    data, optim = cfg.data, cfg.optim
    assert (data.keep, data.prompt_format, data.dev_size, data.max_completion_tokens) == (
        "finished", "bare_request", 100, 500)
    assert (optim.learning_rates, optim.epochs, optim.weight_decay, optim.warmup_ratio, optim.lr_scheduler) == (
        [1e-5, 3e-5, 5e-5], 4, 0.01, 0.1, "linear")
    assert (optim.per_device_batch_size, optim.gradient_accumulation_steps, cfg.seed, optim.deepspeed) == (
        4, 4, 42, "zero2")


def job_args(tmp_path: Path, model_path: str, run_name: str, *extra: str) -> list[str]:
    run = write_distill_run(tmp_path / "distill", model=Path(model_path).name)
    return [f"input={run}", f"model={model_path}", f"output_dir={tmp_path / 'runs'}", f"run_name={run_name}",
            *FAST, *extra]


def summary_of(tmp_path: Path, run_name: str) -> dict:
    return json.loads((tmp_path / "runs" / run_name / "summary.json").read_text())


def assert_learned_and_generates(summary: dict) -> None:
    """The loss fell by more than half, and the exported checkpoint loads in the engine and generates."""
    assert summary["last_loss"] <= 0.5 * summary["first_loss"], summary
    assert_loads_and_generates(summary)


def assert_loads_and_generates(summary: dict) -> None:
    """The exported checkpoint is a plain Hugging Face folder that loads in the engine and generates."""
    assert summary["best_dev_loss"] is not None and summary["tokens_per_s"] > 0 and summary["workers"] == 2
    best = summary["best_checkpoint"]
    metadata, _ = read_metadata(best)
    assert metadata["prompt_format"] == "bare_request" and metadata["prompt_id"] is None
    assert not any(Path(best).glob("global_step*")) and not (Path(best) / "optimizer.pt").exists()

    from PIL import Image

    image = Image.new("RGB", (96, 72), COLOURS["red"])
    messages = [{"role": "system", "content": metadata["system_prompt"]},
                user_message(image_part(image), "Put the red block on the table.")]
    with build_engine(ModelConfig(path=best)) as engine:
        (generation,) = engine.generate([ChatRequest(messages, SamplingParams(max_tokens=24))])
    assert generation.error is None and generation.completion_tokens > 0


def offline_wandb(run_dir: Path) -> list[dict]:
    """Per offline W&B run file under ``run_dir``: its history keys, and its artifacts' references."""
    runs = []
    for path in sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb")):
        keys, refs = set(), []
        for record in records(path):
            kind = record.WhichOneof("record_type")
            if kind == "history":
                keys.update(item.key or "/".join(item.nested_key) for item in record.history.item)
            elif kind == "artifact":
                refs.extend(entry.ref for entry in record.artifact.manifest.contents)
        runs.append({"id": path.stem.removeprefix("run-"), "history": keys, "refs": refs})
    return runs


@pytest.mark.timeout(300)
def test_gemma_two_workers_zero2_learn_the_plans_and_the_checkpoint_generates(ray_local, tmp_path,
                                                                               tiny_gemma_path):
    args = job_args(tmp_path, tiny_gemma_path, "sft", "optim.max_steps=12", "optim.eval_steps=6",
                    "wandb.mode=offline")
    assert run_job("train", TrainConfig, run_train, argv=args) == 0
    summary = summary_of(tmp_path, "sft")
    assert summary["steps"] == 12 and summary["resumed_from_step"] == 0
    assert_learned_and_generates(summary)

    # One W&B run: rank 0's metrics (no other rank's), then the driver's artifact reference to the export.
    trained, exported = offline_wandb(tmp_path / "runs" / "sft")
    assert trained["id"] == exported["id"]
    assert {"train/loss", "train/learning_rate", "train/tokens_per_s", "dev/loss"} <= trained["history"]
    assert all(ref.startswith(Path(summary["best_checkpoint"]).as_uri()) for ref in exported["refs"])
    assert any(ref.endswith("/model.safetensors") for ref in exported["refs"])


def _checkpoints_reported(storage: Path) -> int:
    snapshot = storage / "lr-0.004" / "checkpoint_manager_snapshot.json"
    try:
        return len(json.loads(snapshot.read_text())["checkpoint_results"])
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.timeout(420)
def test_qwen_killed_after_a_checkpoint_resumes_there_and_learns(ray_local, tmp_path, tiny_qwen_path):
    """The Qwen end-to-end run, stopped hard once: both workers wait at the ``checkpoint`` pause point
    once the first checkpoint (step 4) is reported, the driver is killed there (Ray then stops its
    training workers), and the rerun continues from exactly that checkpoint's step."""
    import ray

    pauses = ray_local
    args = job_args(tmp_path, tiny_qwen_path, "resume", "optim.max_steps=16", "optim.eval_steps=4")
    address = ray.get_runtime_context().gcs_address
    # The instance listens on 127.0.0.1 only (start_local_ray): a driver joins it in Ray's loopback mode,
    # else Ray would rewrite the 127.0.0.1 of the address into the host's network address.
    arm(pauses, "checkpoint")
    job = subprocess.Popen([sys.executable, "jobs/train.py", *args, f"ray.address={address}"], cwd=REPO_ROOT,
                           env={**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"},
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    storage = tmp_path / "runs" / "resume" / "checkpoints"
    try:
        deadline = time.time() + 240
        while len(paused_pids(pauses, "checkpoint")) < 2 or _checkpoints_reported(storage) == 0:
            assert job.poll() is None, "the first run ended before its first checkpoint"
            assert time.time() < deadline, (f"within 240 s {len(paused_pids(pauses, 'checkpoint'))} of 2 workers "
                                            f"paused, {_checkpoints_reported(storage)} checkpoints reported")
            time.sleep(0.2)
        assert _checkpoints_reported(storage) == 1  # the workers wait: no second one can come
    finally:
        disarm(pauses, "checkpoint")  # before the kill: the rerun's workers must not wait
        os.killpg(job.pid, signal.SIGKILL)
        job.wait()
    assert not (tmp_path / "runs" / "resume" / "summary.json").exists(), "the first run finished before the kill"

    assert run_job("train", TrainConfig, run_train, argv=args) == 0
    summary = summary_of(tmp_path, "resume")
    assert summary["resumed_from_step"] == 4, summary
    assert summary["first_step_this_run"] == 5  # the step count continues, not from zero
    assert summary["steps"] == 16
    assert_learned_and_generates(summary)


def tensor_digests(folder: str | Path) -> list[str]:
    """The digests of a checkpoint's weight tensors, sorted: equal across the export's renaming of keys."""
    tensors = load_file(str(Path(folder) / "model.safetensors"))
    return sorted(hashlib.sha1(t.contiguous().view(torch.uint8).numpy().tobytes()).hexdigest()
                  for t in tensors.values())


@pytest.mark.timeout(420)  # two Ray Train runs, one after the other
def test_zero3_sweep_exports_the_rate_with_the_lowest_dev_loss(ray_local, tmp_path, tiny_qwen_path):
    # The rate that learns (0.004) comes first and the one that barely moves the weights last: exporting
    # the last trial run (the loop's leftover) instead of the best would fail.
    args = job_args(tmp_path, tiny_qwen_path, "sweep", "optim.learning_rates=[0.004,1.0e-7]",
                    "optim.deepspeed=zero3", "optim.max_steps=2", "optim.eval_steps=2")
    assert run_job("train", TrainConfig, run_train, argv=args) == 0
    summary = summary_of(tmp_path, "sweep")
    trials = {t["learning_rate"]: t for t in summary["trials"]}
    assert sorted(trials) == [1e-7, 0.004] and all(t["steps"] == 2 for t in trials.values())
    dev_losses = {rate: t["best_dev_loss"] for rate, t in trials.items()}
    assert len(set(dev_losses.values())) == 2, dev_losses  # the choice is not a tie
    best = min(dev_losses, key=dev_losses.get)
    assert (summary["best_learning_rate"], summary["best_dev_loss"]) == (best, dev_losses[best])
    assert best == 0.004, dev_losses  # the rate that learns wins
    exported = tensor_digests(summary["best_checkpoint"])
    for rate, trial in trials.items():
        assert (tensor_digests(Path(trial["ray_checkpoint"]) / "checkpoint") == exported) == (rate == best), rate

    # Really ZeRO-3: every rank saved its own partition of the model and optimizer state.
    [step] = (Path(trials[best]["ray_checkpoint"]) / "checkpoint").glob("global_step*")
    for rank in (0, 1):
        state = torch.load(step / f"zero_pp_rank_{rank}_mp_rank_00_model_states.pt", weights_only=False)
        assert state["ds_config"]["zero_optimization"]["stage"] == 3 and state["dp_world_size"] == 2
    assert_loads_and_generates(summary)


@pytest.mark.timeout(300)
def test_plain_ddp_from_the_command_line_builds_a_tiny_model_once_and_exports_one_that_generates(tmp_path):
    """``python jobs/train.py`` with ``optim.deepspeed=null``, on its own local Ray and an empty model
    cache: the driver builds ``tiny:qwen2_5_vl`` before the workers start (a rank-1 worker cannot: it
    saves nothing once torch.distributed is up)."""
    run = write_distill_run(tmp_path / "distill")
    args = [f"input={run}", "model.path=tiny:qwen2_5_vl", f"output_dir={tmp_path / 'runs'}", "run_name=ddp",
            *FAST, "optim.deepspeed=null", "optim.max_steps=4", "optim.eval_steps=2", "ray.num_cpus=2"]
    done = run_job_process("train", *args, env={"SELFREVISION_CACHE": str(tmp_path / "empty-cache")}, timeout=280)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = summary_of(tmp_path, "ddp")
    assert summary["steps"] == 4 and summary["last_loss"] < summary["first_loss"], summary
    [trial] = summary["trials"]
    saved = Path(trial["ray_checkpoint"]) / "checkpoint"
    assert (saved / "optimizer.pt").is_file() and not list(saved.glob("global_step*"))  # torch's state, no DeepSpeed
    assert_loads_and_generates(summary)
