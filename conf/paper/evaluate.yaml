# The paper's Table 1 judged as the published judge judged it: chan0park/SelfReVision
# src/llm_judge_eval.py (commit 3aaadda): GPT-4o with its own prompt (judge_pairwise@authors-v1),
# the text first and the image after it, one order per pair (a coin per pair; seeded here by
# `seed`), no temperature sent (the API's default), no re-asks, a criterion other than exactly
# "A" or "B" a tie, a reply that is not JSON counted in the denominator as nobody's win.
#
#   python jobs/evaluate.py config=conf/paper/evaluate.yaml datasets.0.input=runs/<distill run>
#
# The project's own protocol (both orders, a win only when both agree) is conf/evaluate.yaml's;
# README, "Reproducing the paper", says why it is the default.
seed: 0
datasets:
  - {name: Places, input: runs/paper-distill}   # a run of conf/paper/distill.yaml on vlm_dev_100.csv
comparisons: []          # every distill model's final plan against its own p0 (add best_of_n runs etc.)
judge:
  model: {path: gpt-4o, engine: openai}
  prompt: judge_pairwise@authors-v1
  orders: single
  image_position: last
  parsing: reference
  temperature: null
  parse_retries: 0
unparsed: tie
