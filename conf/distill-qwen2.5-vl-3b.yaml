# SelfReVision as in the paper, for a real checkpoint on GPUs:
#   ray job submit --working-dir . --runtime-env infra/runtime-env.yaml -- python jobs/distill.py \
#       config=conf/distill-qwen2.5-vl-3b.yaml input=s3://bucket/prepare/run1/pairs output_dir=/data/runs
# Every key can still be overridden as key=value.
output_dir: runs
input: null
models:
  - name: qwen2.5-vl-3b
    path: Qwen/Qwen2.5-VL-3B-Instruct
    engine: vllm
    batch_size: 64
    replicas: 4          # one actor per GPU
    num_gpus: 1
    num_cpus: 4
    local:
      dtype: bfloat16
      max_pixels: 401408   # 512 visual tokens at most per image
    vllm:
      tensor_parallel_size: 1
      gpu_memory_utilization: 0.9
      max_model_len: 8192
      enable_prefix_caching: true
      max_num_seqs: 64
      max_num_batched_tokens: null   # tokens per engine step; null: vLLM's default for the device
loop:                # the loop's defaults are the paper's (crv, M=2, R=5, T=0.5, top_p 0.92, 500 tokens)
  max_active: 128
examples_per_batch: 256
wandb:
  mode: online
