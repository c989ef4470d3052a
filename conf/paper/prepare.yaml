# The paper's data preparation (the training pairs behind Tables 1 and 2): Places365, the
# paper's 55 categories, 1,000 images per category, GPT-4o's image filter with the published
# prompt (chan0park/SelfReVision src/image_filtering.py, commit 3aaadda: image_filter@authors-v1,
# text then image; kept only if decision is keep and zoomed-in is ok; an unparseable reply drops
# the image, no re-asks), then GPT-4o goal generation with the paper's prompt (the authors did
# not publish their goal script). The prepare job's defaults are the rest of it.
#
#   python jobs/prepare.py config=conf/paper/prepare.yaml input=/data/places365
input: null
filter:
  prompt: image_filter@authors-v1
  on_invalid: filter
  retries: 0
models:
  - name: gpt-4o
    path: gpt-4o
    engine: openai
    batch_size: 16
    num_cpus: 0.25
    openai:
      api_key_env: OPENAI_API_KEY
      max_concurrency: 16
pricing:             # US dollars per million tokens (the published script's rates)
  gpt-4o: {prompt_usd_per_mtok: 2.5, completion_usd_per_mtok: 10.0}
