"""What every Ray Train worker runs: TRL's ``SFTTrainer`` or ``DPOTrainer`` (``method``; DeepSpeed
inside, LoRA through TRL's ``peft_config``), reporting to Ray Train.

Ray Train has already joined the workers into one process group (NCCL on GPUs, gloo on CPUs)
and set the ranks, so the Hugging Face trainer finds a ready distributed environment and
DeepSpeed joins it. Checkpoints go through Ray Train's documented integration:
``RayTrainReportCallback`` uploads each saved checkpoint with the latest metrics (dev loss
included) and ``prepare_trainer`` wires the trainer to Ray; after a stop, the same run name and
storage path make ``ray.train.get_checkpoint()`` return the latest checkpoint, and the Hugging
Face trainer resumes from it: weights, ZeRO optimizer partitions, scheduler, RNG state and the
step counter.

Each rank saves into its own local folder, deleted once Ray Train has the upload: rank 0 writes
the model, every rank its ZeRO partition, and the uploads of all ranks together form the
checkpoint in storage. Rank 0 alone prints progress and writes to W&B.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import shutil
import tempfile
import time
from typing import Any

import torch
from transformers import PrinterCallback, TrainerCallback
from transformers.trainer_utils import get_last_checkpoint

from selfrevision.config.schema import WandbConfig
from selfrevision.io.faults import pause_point
from selfrevision.tracking import Tracker
from selfrevision.train.checkpoint import MetadataCallback
from selfrevision.train.config import TrainConfig
from selfrevision.train.data import PlanCollator, Splits


@contextlib.contextmanager
def wandb_run(cfg: WandbConfig, run_dir: str, name: str, run_id: str, config: dict[str, Any]):
    """A W&B run with a fixed id: the driver and a resumed run write to the same run as rank 0 did."""
    tracker = Tracker(cfg, run_dir, name, config, job_type="train", run_id=run_id)
    try:
        yield tracker
    finally:
        tracker.finish()


class ProgressCallback(TrainerCallback):
    """Rank 0's console lines and W&B metrics, and the numbers the job's summary reports."""

    def __init__(self, tracker: Tracker | None):
        self.tracker = tracker
        self.started = self.tokens_at = time.time()
        self.tokens = 0  # tokens (prompt, image and plan, all workers) trained on in this run
        self.resumed_from_step = 0
        self.first_step: int | None = None

    def on_train_begin(self, args, state, control, **kwargs):
        self.started = self.tokens_at = time.time()
        self.resumed_from_step = state.global_step
        if state.is_world_process_zero and state.global_step:
            print(f"train: resumed at step {state.global_step}/{state.max_steps}", flush=True)

    def on_step_end(self, args, state, control, **kwargs):
        if self.first_step is None:
            self.first_step = state.global_step
        # The Trainer logs the mean loss since its last log. Logging the step before the last one too
        # makes the last window one step long, so last_loss is the last step's own loss (with
        # logging_first_step, first_loss is the first step's), whatever logging_steps is.
        if state.global_step >= state.max_steps - 1:
            control.should_log = True

    def on_log(self, args, state, control, logs=None, **kwargs):
        logs = logs or {}
        rate = None
        if "num_tokens" in logs:  # TRL's running total of this run's training tokens
            now, tokens = time.time(), int(logs["num_tokens"])
            rate = (tokens - self.tokens) / max(now - self.tokens_at, 1e-9)
            self.tokens, self.tokens_at = tokens, now
        if not state.is_world_process_zero:
            return
        metrics = {
            "train/loss": logs.get("loss"), "train/learning_rate": logs.get("learning_rate"),
            "train/grad_norm": logs.get("grad_norm"), "train/tokens_per_s": rate, "dev/loss": logs.get("eval_loss"),
            # method=dpo: how far the policy prefers the chosen plan, and how often
            "train/reward_margin": logs.get("rewards/margins"), "train/reward_accuracy": logs.get("rewards/accuracies"),
            "dev/reward_margin": logs.get("eval_rewards/margins"),
        }
        if torch.cuda.is_available():
            metrics["train/gpu_mem_gb"] = torch.cuda.max_memory_allocated() / 2**30
        metrics = {k: v for k, v in metrics.items() if v is not None}
        if not metrics:
            return
        if self.tracker is not None:
            self.tracker.log({**metrics, "train/epoch": state.epoch}, step=state.global_step)
        shown = "  ".join(f"{k.replace('train/', '').replace('/', '_')} {v:.4g}" for k, v in metrics.items())
        print(f"train: step {state.global_step}/{state.max_steps}  {shown}", flush=True)

    def summary(self, state) -> dict[str, Any]:
        # Step 1's loss first, the last step's own loss last (on_step_end's extra logs).
        losses = [entry["loss"] for entry in state.log_history if "loss" in entry]
        elapsed = max(self.tokens_at - self.started, 1e-9)
        result = {
            "first_loss": losses[0] if losses else None,
            "last_loss": losses[-1] if losses else None,
            "steps": state.global_step,
            "resumed_from_step": self.resumed_from_step,
            "first_step_this_run": self.first_step,
            "train_tokens": self.tokens,
            "tokens_per_s": self.tokens / elapsed if self.tokens else None,
            "train_time_s": time.time() - self.started,
        }
        if torch.cuda.is_available():
            result["peak_gpu_mem_gb"] = torch.cuda.max_memory_allocated() / 2**30
        return result


class DropLocalCheckpoint(TrainerCallback):
    """Deletes this rank's local copy of a checkpoint once Ray Train has uploaded it (runs after the upload)."""

    def on_save(self, args, state, control, **kwargs):
        last = get_last_checkpoint(args.output_dir)
        if last:
            shutil.rmtree(last, ignore_errors=True)
        pause_point("checkpoint")


def vision_tower(model) -> tuple[str, torch.nn.Module]:
    """The image encoder (Qwen: ``visual``, merger included; Gemma: ``vision_tower``) and its module name."""
    tower = model.get_encoder(modality="image")
    if tower is model:
        raise ValueError(f"{type(model).__name__} has no vision tower to freeze")
    return next(name for name, module in model.named_modules() if module is tower), tower


def freeze_vision_tower(model) -> int:
    """Stop gradients into the image encoder."""
    frozen = 0
    for parameter in vision_tower(model)[1].parameters():
        parameter.requires_grad_(False)
        frozen += parameter.numel()
    return frozen


def _schedule(cfg: TrainConfig, has_dev: bool, checkpointing: bool) -> dict[str, Any]:
    """When the trainer evaluates and saves."""
    by_steps = cfg.optim.eval_steps is not None
    if cfg.selection.rule == "main_sft":  # MicroBatchSelection says when to evaluate and save
        schedule = {"eval_strategy": "no", "save_strategy": "no", "restore_callback_states_from_checkpoint": True}
    else:
        schedule = {"eval_strategy": ("steps" if by_steps else "epoch") if has_dev else "no",
                    "save_strategy": ("steps" if by_steps else "epoch") if checkpointing else "no"}
    if by_steps:
        schedule.update(eval_steps=cfg.optim.eval_steps, save_steps=cfg.optim.eval_steps)
    return schedule


def trainer_args(cfg: TrainConfig, learning_rate: float, output_dir: str, deepspeed: dict | None, use_gpu: bool,
                 has_dev: bool, checkpointing: bool = True):
    """TRL's ``SFTConfig`` or ``DPOConfig`` (by ``method``) for one worker (built before the model, as
    ZeRO-3 partitions at load)."""
    from trl import DPOConfig, SFTConfig

    optim = cfg.optim
    common = dict(
        output_dir=output_dir,
        num_train_epochs=optim.epochs,
        max_steps=optim.max_steps or -1,
        learning_rate=learning_rate,
        weight_decay=optim.weight_decay,
        warmup_steps=optim.warmup_ratio,  # below 1: a fraction of the total steps (optim.schedule_unit's)
        lr_scheduler_type=optim.lr_scheduler,
        optim=optim.optimizer,
        per_device_train_batch_size=optim.per_device_batch_size,
        per_device_eval_batch_size=optim.per_device_batch_size,
        gradient_accumulation_steps=optim.gradient_accumulation_steps,
        max_grad_norm=optim.max_grad_norm,
        activation_checkpointing=optim.gradient_checkpointing,
        bf16=optim.precision == "bf16" or (optim.precision == "auto" and use_gpu),
        use_cpu=not use_gpu,
        deepspeed=copy.deepcopy(deepspeed),
        logging_steps=optim.logging_steps,
        logging_first_step=True,
        disable_tqdm=True,
        report_to=[],
        seed=cfg.seed,
        data_seed=cfg.seed,
        dataloader_num_workers=optim.dataloader_num_workers,
        dataloader_pin_memory=use_gpu,
        # The collators render and tokenize; TRL must not prune the examples' columns.
        remove_unused_columns=False,
        **_schedule(cfg, has_dev, checkpointing),
    )
    if cfg.method == "dpo":
        dpo = cfg.dpo
        return DPOConfig(**common, beta=dpo.beta, loss_type=[dpo.loss_type], label_smoothing=dpo.label_smoothing,
                         max_length=cfg.data.max_length)
    # TRL must not prepare the dataset: PlanCollator does.
    return SFTConfig(**common, dataset_kwargs={"skip_prepare_dataset": True}, max_length=None)


def load_model(cfg: TrainConfig, args, deepspeed: dict | None, use_gpu: bool):
    """The processor, the model from its checkpoint (the vision tower frozen if asked) and TRL's
    ``peft_config`` (None: full fine-tuning)."""
    if not use_gpu:
        os.environ.setdefault("DS_ACCELERATOR", "cpu")
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from selfrevision.models.tiny import resolve_model_path
    from selfrevision.train.lora import lora_config

    if deepspeed:
        import deepspeed as ds

        # Join DeepSpeed's comm layer to Ray Train's process group before the model loads: ZeRO-3
        # partitions at load time by world size (accelerate does this itself only on GPUs).
        ds.init_distributed(auto_mpi_discovery=False)
    model_path = resolve_model_path(cfg.model.path)
    processor = AutoProcessor.from_pretrained(model_path)
    model = AutoModelForImageTextToText.from_pretrained(
        model_path, dtype=torch.bfloat16 if args.bf16 else torch.float32,
        attn_implementation=cfg.model.local.attn_implementation,
    )
    frozen = vision_tower(model)[0] if cfg.optim.freeze_vision_tower else None
    if frozen and not cfg.lora.enabled:  # with LoRA the base is frozen anyway; the tower gets no adapters
        freeze_vision_tower(model)
    return processor, model, lora_config(cfg.lora, exclude=frozen)


def _with_selection(cfg: TrainConfig, callbacks: list) -> list:
    if cfg.selection.rule != "main_sft":
        return callbacks
    from selfrevision.train.recipe import MicroBatchSelection

    return [MicroBatchSelection.from_config(cfg.selection, cfg.optim.gradient_accumulation_steps), *callbacks]


def build_sft_trainer(cfg: TrainConfig, splits: Splits, learning_rate: float, output_dir: str,
                      deepspeed: dict | None, use_gpu: bool, callbacks: list, checkpointing: bool = True):
    """The worker's ``SFTTrainer``: the model from its checkpoint, the plan collator, the splits, and
    the recipe switches TRL has no argument for (:mod:`selfrevision.train.recipe`)."""
    from datasets import Dataset

    from selfrevision.train.recipe import RecipeSFTTrainer

    args = trainer_args(cfg, learning_rate, output_dir, deepspeed, use_gpu, bool(splits.dev), checkpointing)
    processor, model, peft_config = load_model(cfg, args, deepspeed, use_gpu)
    data = cfg.data
    trainer = RecipeSFTTrainer(
        model=model, args=args, processing_class=processor, recipe=cfg.optim, peft_config=peft_config,
        data_collator=PlanCollator(processor, data.max_completion_tokens, cfg.max_pixels, cfg.model.local.min_pixels,
                                   max_length=data.max_length, target_format=data.target_format),
        train_dataset=Dataset.from_list(splits.train),
        eval_dataset=Dataset.from_list(splits.dev) if splits.dev else None,
        callbacks=_with_selection(cfg, callbacks),
    )
    trainer.remove_callback(PrinterCallback)  # without tqdm it prints every log dict; ProgressCallback reports
    return trainer


def build_dpo_trainer(cfg: TrainConfig, splits: Splits, learning_rate: float, output_dir: str,
                      deepspeed: dict | None, use_gpu: bool, callbacks: list, checkpointing: bool = True):
    """The worker's ``DPOTrainer`` on the preference pairs; its reference model is TRL's choice: the
    base model with the adapters switched off under LoRA, else a frozen copy loaded from ``model.path``."""
    from selfrevision.train.preference import PreferenceCollator, preference_dataset
    from selfrevision.train.recipe import RecipeDPOTrainer

    args = trainer_args(cfg, learning_rate, output_dir, deepspeed, use_gpu, bool(splits.dev), checkpointing)
    processor, model, peft_config = load_model(cfg, args, deepspeed, use_gpu)
    trainer = RecipeDPOTrainer(
        model=model, ref_model=None, args=args, processing_class=processor, recipe=cfg.optim,
        peft_config=peft_config,
        data_collator=PreferenceCollator(processor, cfg.max_pixels, cfg.model.local.min_pixels, cfg.data.max_length),
        train_dataset=preference_dataset(splits.train),
        eval_dataset=preference_dataset(splits.dev) if splits.dev else None,
        callbacks=_with_selection(cfg, callbacks),
    )
    trainer.remove_callback(PrinterCallback)
    return trainer


BUILDERS = {"sft": build_sft_trainer, "dpo": build_dpo_trainer}


def train_loop_per_worker(config: dict[str, Any]) -> dict[str, Any]:
    """One worker of one training run (one learning rate); ``config`` comes from :mod:`pipelines.train`.

    Returns the run's numbers (rank 0's become ``Result.return_value``).
    """
    import ray
    import ray.train
    from ray.train.huggingface.transformers import RayTrainReportCallback, prepare_trainer

    cfg = TrainConfig.model_validate(config["cfg"])
    splits: Splits = ray.get(config["splits"])
    learning_rate = config["learning_rate"]
    rank = ray.train.get_context().get_world_rank()
    metadata = {**splits.spec.metadata(), "base_model": cfg.model.path, "method": cfg.method,
                "lora": cfg.lora.model_dump(mode="json") if cfg.lora.enabled else None, "learning_rate": learning_rate,
                "max_pixels": cfg.max_pixels, "min_pixels": cfg.model.local.min_pixels,
                "max_completion_tokens": cfg.data.max_completion_tokens,
                "run_name": cfg.run_name}
    with contextlib.ExitStack() as stack:
        # Registered first so it runs last: the trainer's output folder goes after everything else has closed.
        local_dir = tempfile.mkdtemp(prefix=f"selfrevision-sft-rank{rank}-")
        stack.callback(shutil.rmtree, local_dir, ignore_errors=True)
        tracker = None
        if rank == 0:
            tracker = stack.enter_context(wandb_run(cfg.wandb, config["run_dir"], config["trial"], config["wandb_id"],
                                                    {**cfg.model_dump(mode="json"), **metadata}))
            tracker.use_dataset(splits.shards, splits.artifact)
        progress = ProgressCallback(tracker)
        # Order matters on save: metadata into the folder, upload it, then drop the local copy.
        callbacks = [MetadataCallback(metadata), RayTrainReportCallback(), DropLocalCheckpoint(), progress]
        trainer = BUILDERS[cfg.method](cfg, splits, learning_rate, local_dir, config["deepspeed"], config["use_gpu"],
                                       callbacks)
        trainer = prepare_trainer(trainer)
        checkpoint = ray.train.get_checkpoint()
        if checkpoint:
            with checkpoint.as_directory() as folder:
                trainer.train(resume_from_checkpoint=os.path.join(folder, RayTrainReportCallback.CHECKPOINT_NAME))
        else:
            trainer.train()
        summary = progress.summary(trainer.state)
        if tracker is not None:
            tracker.summary({k: v for k, v in summary.items() if v is not None and not math.isnan(float(v))})
    return summary
