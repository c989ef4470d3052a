# The train job's defaults: the paper's SFT recipe on the tiny local Qwen2.5-VL (random weights).
# input= is a distill run folder (its <model name>/shards are read), a shard folder itself, or a folder
# jobs/export.py wrote (sft for method=sft, preference for method=dpo: its splits and text as exported).
# Every key can be overridden as key=value, e.g. model=Qwen/Qwen2.5-VL-3B-Instruct scaling.num_workers=2.
output_dir: runs
input: null
image_root: null       # joined to relative image paths of the shards
limit: null            # use at most this many usable rows (a stable subset)
method: sft            # sft (the paper) | dpo (preference pairs: final plan chosen over p0; beyond the paper)
seed: 42               # the published code's seed
model:                 # the one model fine-tuned; model=PATH sets model.path
  name: tiny-qwen2.5-vl   # also the distill model folder read under input= (see data.source_model)
  path: tiny:qwen2_5_vl
  local:
    max_pixels: 200704    # 448x448: the same pixel budget the engines use at inference
    attn_implementation: null   # e.g. sdpa; Gemma 3 must not use flash attention
data:
  keep: finished       # finished | improved (only plans that beat p0); error rows never
  strategy: null       # only rows of this distill strategy
  source_model: null   # read <input>/<source_model>/shards instead of the trained model's
  prompt_format: bare_request   # bare_request (published code) | planning_instruction (paper prompt)
  system_prompt: system@qwen-default-v1   # a system@<version> template (system@authors-v1: the published one) or null
  planning_prompt: initial_plan
  wrap_plan_tags: null # null: <plan> tags exactly with planning_instruction
  target_format: plan  # plan | main_sft (main_sft.py's: "|" steps on lines, then " " + EOS inside the turn)
  dev_size: 100        # held-out dev examples (best checkpoint by dev loss)
  dev_split: hash      # hash (stable salted hash of example_id) | sample (main_sft.py's DataFrame.sample draw)
  dev_salt: selfrevision-dev-v1
  max_completion_tokens: 500   # plan tokens trained on (null: no cap)
  max_length: null     # tokens of a whole example, the end cut (null: no cap)
  max_pixels: null     # null: model.local.max_pixels
optim:
  epochs: 4
  max_steps: null
  learning_rates: [1.0e-5, 3.0e-5, 5.0e-5]   # the paper's sweep; the best by dev loss is exported
  weight_decay: 0.01
  weight_decay_params: no_bias_norm   # no_bias_norm (the HF trainer's) | all (main_sft.py)
  warmup_ratio: 0.1
  lr_scheduler: linear
  schedule_unit: optimizer_steps   # optimizer_steps | micro_batches (main_sft.py: sized in micro-batches, stepped per optimizer step)
  optimizer: adamw_torch   # the HF trainer's torch AdamW, handed to DeepSpeed (no compiled DeepSpeed ops)
  per_device_batch_size: 4
  gradient_accumulation_steps: 4
  loss_scaling: window # a micro-batch's token mean / its window's length | accumulation_steps (main_sft.py: / 4 always)
  max_grad_norm: 1.0   # 0: no clipping
  gradient_checkpointing: true
  freeze_vision_tower: false
  precision: auto      # bf16 on GPU, fp32 on CPU
  deepspeed: zero2     # zero2 | zero3 (conf/deepspeed/) | a .json path | null (plain DDP)
  eval_steps: null     # null: dev loss + checkpoint at every epoch end (selection.rule=every_eval)
  logging_steps: 10
  dataloader_num_workers: 0
selection:             # when dev loss is measured, which checkpoints may be exported, early stop
  rule: every_eval     # every_eval (optim.eval_steps) | main_sft (main_sft.py's rule, counted in micro-batches:)
  report_every: 400    #   dev loss every this many micro-batches
  skip_first: 600      #   earlier evaluations neither set the best nor count as worse
  save_every: 800      #   a new best is checkpointed only at multiples of this (main_sft.py: 2 x report_every)
  patience: 5          #   stop after more than this many evaluations worse than the best
scaling:
  num_workers: 1
  use_gpu: null        # null: GPUs when the cluster has them
  cpus_per_worker: 1
  gpus_per_worker: 1
checkpoint:
  storage_path: null   # local folder or s3://... (null: <run_dir>/checkpoints)
  num_to_keep: 2
  export_path: null    # null: <storage>/best
  max_failures: 0
lora:                  # LoRA adapters through TRL's peft_config instead of full fine-tuning
  enabled: false
  r: 16
  alpha: 32
  dropout: 0.05
  target_modules: all-linear   # or a list of module-name suffixes (q_proj, v_proj, ...) or a regex
  merge: true          # export the merged model (false: the adapter folder)
dpo:                   # method=dpo (TRL's DPOTrainer; reference: the base model / adapters off)
  beta: 0.1
  loss_type: sigmoid
  label_smoothing: 0.0
push_to_hub: null      # ORG/NAME: push the export with a model card (needs HF_TOKEN)
hub_private: true
wandb:
  mode: offline
ray:
  address: null        # null: RAY_ADDRESS (`ray job submit` sets it), else a new local instance; auto: the cluster `ray start` left here; or an address
  num_cpus: null
