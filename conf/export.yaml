# The export job's defaults: a distill run's rows as a Hugging Face dataset (train / dev, TRL's formats).
# input= is a distill run folder (its <model>/shards are read) or a shard folder itself.
# data.* is the train job's section with its defaults: give both jobs the same data.*, limit and seed
# and they keep the same rows, with the same text, and hold out the same dev set.
output_dir: runs
input: null
output: null           # the dataset folder (null: <run_dir>/dataset); empty, or an earlier export's
format: sft            # sft (images + messages) | preference (images, prompt, chosen, rejected) | full (every column)
image_root: null       # joined to relative image paths of the shards
limit: null            # at most this many usable rows (the train job's stable subset)
seed: 42               # dev_split=sample's draw (the train job's default)
data:
  keep: finished       # finished | improved (only plans that beat p0); error rows never
  strategy: null       # only rows of this distill strategy
  source_model: null   # read <input>/<source_model>/shards (null: the run's only model)
  prompt_format: bare_request   # bare_request | planning_instruction (as the train job)
  system_prompt: system@qwen-default-v1   # the system turn of every record (the train job's)
  planning_prompt: initial_plan
  wrap_plan_tags: null
  target_format: plan
  dev_size: 100        # held-out dev examples
  dev_split: hash      # hash | sample (as the train job)
  dev_salt: selfrevision-dev-v1
  max_completion_tokens: 500   # the trainer's caps and pixel budget: not applied to an export
  max_length: null
  max_pixels: null
rows_per_file: 1000    # rows per parquet file: the most the job holds at once, per split
license: other         # the card's license id
push_to_hub: null      # ORG/NAME: upload the folder to this Hub dataset repo (needs HF_TOKEN)
private: true          # a new Hub repo is private
wandb:
  mode: offline        # the exported folder becomes a W&B dataset artifact (disabled: nothing logged)
ray:
  address: null        # not used: the export runs in the driver, without Ray
  num_cpus: null
