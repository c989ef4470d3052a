"""The train job's configuration (``conf/train.yaml``): data rule, prompt format, optimisation, scale.

Defaults follow the paper's SFT recipe (4 epochs, learning rates 1e-5 / 3e-5 / 5e-5 swept and the
best kept by dev loss, weight decay 0.01, linear warmup over 10% of the steps, 100 held-out dev
examples, 500 completion tokens) and the published code where the paper is silent (seed 42,
batch 4 x gradient accumulation 4, the bare user request as the prompt). How the published
``main_sft.py`` actually ran (its schedule sized in micro-batches, its loss scaling, no clipping,
its dev draw, target text and checkpoint rule) is a setting of each key below, not the default;
``conf/paper/train.yaml`` sets them all. Beyond the paper: ``method=dpo`` (preference pairs), ``lora``
(adapters instead of every weight) and ``push_to_hub``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from selfrevision.config.schema import JobConfig, ModelConfig, StrictModel
from selfrevision.prompts import SystemPrompt
from selfrevision.train.records import PromptFormat


class TrainDataConfig(StrictModel):
    """Which distill rows become training examples, and how an example is shown to the model."""

    keep: Literal["finished", "improved"] = "finished"
    """finished: every row that has a final plan; improved: only rows whose plan beat p0.
    Error rows are never used."""
    strategy: str | None = None
    """Use only rows of this distill strategy (null: all strategies present in the shards)."""
    source_model: str | None = None
    """Whose shards to read under a distill run folder (null: the trained model's name)."""
    prompt_format: PromptFormat = "bare_request"
    """bare_request: the user's request alone (the published code); planning_instruction: the
    paper's planning prompt around it. Saved with the checkpoint for evaluation."""
    system_prompt: SystemPrompt = "system@qwen-default-v1"
    """A system@<version> template sent as every example's system turn (system@authors-v1: the
    published code's robot-planner prompt; the default is Qwen2.5-VL's own default text), or
    null / "" for none. Saved with the checkpoint (as text) so evaluation sends the same."""
    planning_prompt: str = "initial_plan"
    """The planning prompt put around the request under prompt_format=planning_instruction (an initial_plan
    template with the one field user_input)."""
    wrap_plan_tags: bool | None = None
    """Wrap the completion in <plan>...</plan> (null: exactly when the planning instruction asks for it)."""
    target_format: Literal["plan", "main_sft"] = "plan"
    r"""plan: the final plan, stripped (in <plan> tags when wrap_plan_tags), closed by the chat template's
    end of turn. main_sft: main_sft.py's target: "|"-separated steps one per line, of a text with
    exactly one blank line only the part after it, then " " and the tokenizer's EOS token before the
    template's own end of turn (Qwen: "<plan text> <|im_end|><|im_end|>\n")."""
    dev_size: int = Field(100, ge=0)
    """Held-out dev examples, by whose loss the best checkpoint is chosen; 0: none."""
    dev_split: Literal["hash", "sample"] = "hash"
    """hash: the dev_size examples with the lowest salted hash of their example_id (the same set
    whatever the shard order). sample: main_sft.py's draw, pandas' DataFrame.sample(frac=1,
    random_state=seed) over the rows in example_id order, its first dev_size rows."""
    dev_salt: str = "selfrevision-dev-v1"
    """Salt of the dev-split hash: changing it draws a different dev set."""
    max_completion_tokens: int | None = Field(500, ge=1)
    """Tokens of the plan trained on, the rest cut (null: no cap)."""
    max_length: int | None = Field(None, ge=1)
    """Tokens of a whole example (prompt, image tokens, plan), the end cut (null: no cap; main_sft.py
    cut at its --max_tokens 800 + 432)."""
    max_pixels: int | None = Field(None, ge=28 * 28)
    """Pixel budget per image (null: the model's ``local.max_pixels``, the same budget the engines use)."""


class OptimConfig(StrictModel):
    """What each worker's TRL ``SFTTrainer`` is told."""

    epochs: float = Field(4.0, gt=0)
    """Passes over the training examples (fractions allowed)."""
    max_steps: int | None = Field(None, ge=1)
    """Stop after this many optimizer steps (null: run all epochs)."""
    learning_rates: list[float] = Field(default_factory=lambda: [1e-5, 3e-5, 5e-5], min_length=1)
    """One training run per learning rate; the one with the best dev loss is exported."""
    weight_decay: float = Field(0.01, ge=0)
    """AdamW's weight decay (of the parameters weight_decay_params names)."""
    weight_decay_params: Literal["no_bias_norm", "all"] = "no_bias_norm"
    """no_bias_norm: decay every parameter but biases and norm weights (the Hugging Face trainer's
    rule); all: every parameter (main_sft.py's AdamW(model.parameters()))."""
    warmup_ratio: float = Field(0.1, ge=0, lt=1)
    """Share of the schedule over which the learning rate warms up linearly."""
    lr_scheduler: str = "linear"
    """Hugging Face's lr_scheduler_type (linear, cosine, constant, ...)."""
    schedule_unit: Literal["optimizer_steps", "micro_batches"] = "optimizer_steps"
    """What the schedule's length and warmup count; it steps once per optimizer step either way.
    optimizer_steps: the optimizer steps. micro_batches: main_sft.py's sizing, every micro-batch
    of training (warmup_ratio of them as warmup), so with accumulation 4 the warmup lasts 40% of
    the run and the last step's rate is about 83% of the peak."""
    optimizer: str = "adamw_torch"
    """Hugging Face's optim name; adamw_torch: torch's AdamW, handed to DeepSpeed (no compiled DeepSpeed
    ops)."""
    per_device_batch_size: int = Field(4, ge=1)
    """Examples per worker per micro-batch (training and dev)."""
    gradient_accumulation_steps: int = Field(4, ge=1)
    """Micro-batches per optimizer step."""
    loss_scaling: Literal["window", "accumulation_steps"] = "window"
    """A step's gradient is that of its micro-batches' losses, each the mean over its plan tokens
    divided by: window, the micro-batches in its window (the Hugging Face trainer's rule for these
    VLMs, whose loss takes no token count); accumulation_steps, gradient_accumulation_steps even in
    an epoch's last, shorter window (main_sft.py: that step is smaller)."""
    max_grad_norm: float = Field(1.0, ge=0)
    """Gradient-norm clipping threshold; 0: no clipping (main_sft.py)."""
    gradient_checkpointing: bool = True
    """Recompute activations in the backward pass instead of keeping them: less memory, more compute."""
    freeze_vision_tower: bool = False
    """Train without the image encoder: its weights get no gradient."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Training precision; auto: bf16 on GPU, fp32 on CPU."""
    deepspeed: str | None = "zero2"
    """A file name in conf/deepspeed/ (zero2, zero3) or a path to a DeepSpeed JSON; null: plain DDP."""
    eval_steps: int | None = Field(None, ge=1)
    """Evaluate on the dev set and checkpoint every this many steps (null: at the end of each epoch;
    selection.rule=every_eval)."""
    logging_steps: int = Field(10, ge=1)
    """Optimizer steps between logged training losses."""
    dataloader_num_workers: int = Field(0, ge=0)
    """Data-loading processes per worker (0: in the training process)."""


class SelectionConfig(StrictModel):
    """When dev loss is measured, which checkpoints may be exported, and when a run stops early."""

    rule: Literal["every_eval", "main_sft"] = "every_eval"
    """every_eval: dev loss and a checkpoint every optim.eval_steps optimizer steps (null: each
    epoch's end), the lowest dev loss exported. main_sft: main_sft.py's rule, counted in
    micro-batches over all epochs: dev loss every report_every; from skip_first on, a loss below
    the best so far is the new best, checkpointed only if the count is a multiple of save_every;
    the run stops once more than patience evaluations were worse than the best."""
    report_every: int = Field(400, ge=1)
    """rule=main_sft: dev loss every this many micro-batches."""
    skip_first: int = Field(600, ge=0)
    """rule=main_sft: evaluations before this many micro-batches neither set the best nor count as worse."""
    save_every: int = Field(800, ge=1)
    """rule=main_sft: a new best is checkpointed only at multiples of this many micro-batches (main_sft.py:
    2 x report_every)."""
    patience: int = Field(5, ge=0)
    """rule=main_sft: the run stops after more than this many evaluations worse than the best."""


class ScalingSettings(StrictModel):
    """Ray Train's ``ScalingConfig``: how many workers, and what each one holds."""

    num_workers: int = Field(1, ge=1)
    """Training workers (data-parallel ranks)."""
    use_gpu: bool | None = None
    """Whether workers train on GPUs; null: use GPUs when the Ray cluster has any."""
    cpus_per_worker: float = Field(1.0, gt=0)
    """CPUs each worker reserves from Ray."""
    gpus_per_worker: float = Field(1.0, ge=0)
    """GPUs each worker reserves from Ray when it trains on GPUs."""


class CheckpointSettings(StrictModel):
    """Where Ray Train keeps checkpoints and where the best one is exported."""

    storage_path: str | None = None
    """A local folder or an object-store URI; runs go under ``<storage_path>/<run_name>/``
    (null: ``<run_dir>/checkpoints``)."""
    num_to_keep: int = Field(2, ge=1)
    """Checkpoints Ray Train keeps per learning rate (the best by dev loss, and the latest)."""
    export_path: str | None = None
    """Where the best checkpoint goes as a plain Hugging Face folder (null: ``<storage>/best``)."""
    max_failures: int = Field(0, ge=0)
    """Worker failures Ray Train recovers from in one run by restarting from the latest checkpoint."""


class LoraSettings(StrictModel):
    """LoRA adapters (PEFT's ``LoraConfig``, handed to TRL as ``peft_config``) instead of full fine-tuning."""

    enabled: bool = False
    """Train LoRA adapters on a frozen base model instead of every weight."""
    r: int = Field(16, ge=1)
    """The adapters' rank."""
    alpha: float = Field(32, gt=0)
    """LoRA's scaling numerator (the update is scaled by alpha / r)."""
    dropout: float = Field(0.05, ge=0, lt=1)
    """Dropout on the adapters' input."""
    target_modules: str | list[str] = "all-linear"
    """The layers that get adapters: all-linear (PEFT's every linear layer but the output head), a list
    of module-name suffixes (q_proj, v_proj, ...) or a regular expression over full module names. With
    optim.freeze_vision_tower the image encoder gets none."""
    merge: bool = True
    """Export the base model with the adapters merged in (a plain checkpoint every engine loads); false:
    export the adapter folder (adapter_config.json naming its base model), which transformers loads
    with peft installed."""


class DpoSettings(StrictModel):
    """Direct preference optimisation (TRL's ``DPOTrainer``) on the distill run's improved examples."""

    beta: float = Field(0.1, gt=0)
    """How far the policy may drift from the reference model (higher: less)."""
    loss_type: str = "sigmoid"
    """TRL's DPO loss: sigmoid (the DPO paper's), ipo, hinge, robust, ..."""
    label_smoothing: float = Field(0.0, ge=0, lt=0.5)
    """The share of preference labels assumed flipped (robust / cDPO losses)."""


class TrainConfig(JobConfig):
    """``conf/train.yaml``: ``input`` is a distill run folder (or its ``<model>/shards`` folder), or a
    folder ``jobs/export.py`` wrote (format=sft for method=sft, preference for method=dpo), trained on
    with the splits and the prompt text it was exported with."""

    method: Literal["sft", "dpo"] = "sft"
    """sft: supervised fine-tuning on the final plans (the paper). dpo: preference optimisation on the
    examples the loop improved, the final plan chosen over p0 (beyond the paper; see dpo)."""
    seed: int = 42
    """Seed of the trainer and its data order, and of dev_split=sample's draw; 42: the published code's
    seed."""
    model: ModelConfig = Field(default_factory=ModelConfig)
    """The one model fine-tuned (its name is also the distill model folder read under ``input``);
    ``model=PATH`` on the command line sets ``model.path`` and keeps its other settings."""
    data: TrainDataConfig = Field(default_factory=TrainDataConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    selection: SelectionConfig = Field(default_factory=SelectionConfig)
    scaling: ScalingSettings = Field(default_factory=ScalingSettings)
    checkpoint: CheckpointSettings = Field(default_factory=CheckpointSettings)
    lora: LoraSettings = Field(default_factory=LoraSettings)
    dpo: DpoSettings = Field(default_factory=DpoSettings)
    push_to_hub: str | None = Field(None, pattern=r"^[\w.-]+/[\w.-]+$")
    """ORG/NAME: push the exported checkpoint to this Hugging Face Hub model repo, with a model card
    (needs HF_TOKEN in the environment); null: no push."""
    hub_private: bool = True
    """Create the Hub repo private (an existing repo keeps its visibility)."""

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.selection.rule == "main_sft":
            if not self.data.dev_size:
                raise ValueError("selection.rule: main_sft keeps checkpoints by dev loss; it needs data.dev_size > 0")
            if self.optim.eval_steps is not None:
                raise ValueError("optim.eval_steps: not read under selection.rule=main_sft, which evaluates every "
                                 "selection.report_every micro-batches; set it to null")
        if self.method == "dpo":
            self._check_dpo()
        return self

    def _check_dpo(self) -> None:
        """The published recipe's SFT-only switches have no meaning for a preference loss."""
        if self.optim.loss_scaling != "window":
            raise ValueError("optim.loss_scaling: method=dpo scales its loss as TRL does; set it to window")
        if self.data.target_format != "plan":
            raise ValueError("data.target_format: method=dpo trains on plan completions; set it to plan")

    def models_in_use(self) -> list[tuple[str, ModelConfig]]:
        return [("model", self.model)]

    def hub_repos_in_use(self) -> list[tuple[str, str]]:
        return [("push_to_hub", self.push_to_hub)] if self.push_to_hub else []

    @property
    def max_pixels(self) -> int:
        return self.data.max_pixels or self.model.local.max_pixels
