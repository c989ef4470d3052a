# The paper's SFT (SelfReVision+SFT rows of Table 1): chan0park/SelfReVision src/main_sft.py
# (commit 3aaadda): the authors' system turn, the user request alone as the prompt, the final
# plan as the completion (loss on it only), lr sweep 1e-5 / 3e-5 / 5e-5, 4 epochs, weight decay
# 0.01, batch 4 x accumulation 4, 10% linear warmup, seed 42, best checkpoint by dev loss on 100
# held-out examples: the train job's defaults are these, so only the model and the system turn
# are set. One process on one GPU, no DeepSpeed, as published.
#
#   python jobs/train.py config=conf/paper/train.yaml input=runs/<conf/paper/distill.yaml run>
input: null
model:
  name: qwen2.5-vl-3b      # also the distill model folder read under input=
  path: Qwen/Qwen2.5-VL-3B-Instruct
  local:
    max_pixels: 12845056   # qwen_vl_utils' default budget, as published
data:
  system_prompt: system@authors-v1
optim:
  deepspeed: null
scaling:
  num_workers: 1
  use_gpu: true
