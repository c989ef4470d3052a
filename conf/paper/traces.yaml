# The paper's real-world path-trace study (embodied evaluation, "real-world setting"; reported in the
# text, not in a table: 70% of SelfReVision's steps got a path rated correct against 61% of the base
# plans'), with the plans as chan0park/SelfReVision src/main_hamster.py (commit 3aaadda) writes them:
# its action-restricted prompts for p0, critique, revise and verify (*@authors-hamster-v1), the
# authors' system turn, its --max_refinement_per_round default of 2, crv_reference in early-stop mode
# as in conf/paper/distill.yaml, replies read as its code reads them, 500 new tokens; Gemma 3 12B
# (the paper also ran 27B: traces.planner.path=google/gemma-3-27b-it). Every step's path comes from a
# HAMSTER server asked with HAMSTER's own client prompt (hamster_path@hamster-beta-v1); people rate
# each step on rating_sheet.html (or ratings.csv), and the second command gives the share per method.
#
#   python jobs/evaluate.py config=conf/paper/traces.yaml input=hamster_eval.csv image_root=DIR \
#       traces.path_model.openai.base_url=http://<hamster server>:8000
#   python jobs/evaluate.py config=conf/paper/traces.yaml traces.ratings=runs/<run>/ratings.csv
#
# Not published, so not reproduced: which HAMSTER checkpoint and sampling served the paths, whether
# main_hamster.py ran with --early_stop, and which 10 of hamster_eval.csv's 12 rows the paper counts.
suite: traces
input: null               # the published hamster_eval.csv (its photos are not released)
traces:
  methods: [p0, crv_reference]
  planner:
    name: gemma-3-12b
    path: google/gemma-3-12b-it
    engine: vllm
    num_gpus: 1
    local:
      dtype: bfloat16     # the published scripts load in bf16
  loop:
    strategy: crv_reference
    revisions_per_round: 2   # main_hamster.py's default
    early_stop: true
    parsing: reference
    system_prompt: system@authors-v1
