# The paper's block-building study (Table 4), the plans as chan0park/SelfReVision
# src/main_blocks.py (commit 3aaadda) writes them: its block prompts (the layout first, the list of
# items, its two worked examples) for p0, critique, revise and verify, the authors' system turn,
# crv_reference with M=2 in early-stop mode as in conf/paper/distill.yaml, replies read as its
# code reads them, 500 new tokens. The scenes have the block counts and colours, in the listed
# order, of the five scenes of validation-data/block_eval.csv (14 goals x 5 scenes = 70 cases);
# where the blocks stand is drawn from each scene's seed.
#
#   python jobs/evaluate.py config=conf/paper/blocks.yaml [embodied.planner.path=google/gemma-3-12b-it]
#
# Substitutes (README, "Reproducing the paper"): the project's pybullet block world and its
# automatic scorer stand in for the authors' Ravens scenes rated by people.
suite: embodied
embodied:
  planner:
    name: qwen2.5-vl-3b
    path: Qwen/Qwen2.5-VL-3B-Instruct
    engine: vllm
    num_gpus: 1
    local:
      dtype: bfloat16
  methods: [p0, crv_reference]
  request_template: "{goal}"   # the goal alone: the block prompts list the items themselves
  loop:
    strategy: crv_reference
    revisions_per_round: 2     # main_blocks.py's default
    early_stop: true
    parsing: reference
    system_prompt: system@authors-v1
    prompts:
      initial_plan: initial_plan@authors-blocks-v1
      critique: critique@authors-blocks-v1
      revise: revise@authors-blocks-v1
      verify: verify@authors-blocks-v1
  scenes:                      # block_eval.csv's images, by name
    - {name: place-blocks_0, n_blocks: 5, seed: 500, colours: [red, yellow, pink, blue, green]}
    - {name: place-blocks_1, n_blocks: 5, seed: 501, colours: [pink, blue, green, red, yellow]}
    - {name: place-blocks_2, n_blocks: 5, seed: 502, colours: [blue, pink, green, red, yellow]}
    - {name: place-blocks_3, n_blocks: 5, seed: 503, colours: [green, blue, yellow, red, pink]}
    - {name: place-blocks_8_4, n_blocks: 8, seed: 804,
       colours: [gray, pink, yellow, red, brown, orange, green, purple]}
