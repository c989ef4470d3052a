"""The vLLM engine against the transformers engine on one tiny Qwen2.5-VL, in fp32 on CPU.

Both engines run in this process (.venv-vllm) on the same checkpoint, images and prompts, so any
difference is the engine's: prompt rendering, image handling, sampling or scoring.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import pytest

from selfrevision.engines import ChatRequest, EngineError, SamplingParams, image_part, user_message
from selfrevision.engines.vllm_engine import CPU_SETTINGS
from selfrevision.paths import REPO_ROOT
from tests.vllm.cpu_vllm import generate_in_fresh_process, needs_vllm, vllm_model_config

# Each test runs vLLM (the first also starts the session's engine: ~15 s idle, minutes on a busy
# shared CPU); the fresh-process ones start their own.
pytestmark = [needs_vllm, pytest.mark.timeout(600)]

SYSTEM = {"role": "system", "content": "You are a careful robot planner."}
# Log-probabilities of the same fp32 logits through different kernels (vLLM's CPU attention and
# fused ops vs. PyTorch SDPA) differ by float32 rounding, ~1e-6 here; a real mismatch (a shifted
# position, a missing image token, the wrong token) moves a random model's log-probabilities by
# far more than 1e-2. 1e-4 leaves 100x headroom over rounding and none for a real fault.
LOGPROB_TOLERANCE = 1e-4


def chat(*parts, max_tokens: int = 12, system: bool = True, **sampling) -> ChatRequest:
    messages = ([SYSTEM] if system else []) + [user_message(*parts)]
    return ChatRequest(messages, SamplingParams(max_tokens=max_tokens, **sampling))


def varied_requests(images) -> list[ChatRequest]:
    """Images of every size and mode, two images, no image, no system prompt, different lengths."""
    return [
        chat(image_part(images[0]), "Put the red block on the green one."),
        chat(image_part(images[1]), "Clear the table, then stack the cups next to the sink please."),
        chat(image_part(images[2]), "What should the robot do first?", system=False),
        chat(image_part(images[3]), "Go."),
        chat(image_part(images[0]), image_part(images[2]), "Compare both scenes."),
        chat("No image in this one: list three steps to water the plants.", max_tokens=20),
    ]


def test_greedy_generation_equals_transformers(vllm_engine, hf_engine, scene_images):
    requests = varied_requests(scene_images)
    ours, reference = vllm_engine.generate(requests), hf_engine.generate(requests)
    assert [g.text for g in ours] == [g.text for g in reference]
    assert [(g.prompt_tokens, g.completion_tokens, g.finish_reason) for g in ours] == [
        (g.prompt_tokens, g.completion_tokens, g.finish_reason) for g in reference]
    assert len({g.text for g in ours}) > 1, "all outputs equal: the comparison would prove little"


def test_choice_scores_agree_with_transformers(vllm_engine, hf_engine, scene_images):
    """Single-token choices (one shared next-token row) and multi-token ones (prompt logprobs)."""
    requests = varied_requests(scene_images)
    choices = ["yes", "no", "Plan 2", "yes, plan two is better"]
    assert {len(vllm_engine.tokenizer(c, add_special_tokens=False)["input_ids"]) for c in choices} != {1}
    ours = vllm_engine.score_choices(requests, choices)
    reference = hf_engine.score_choices(requests, choices)
    for mine, theirs in zip(ours, reference, strict=True):
        assert mine.prompt_tokens == theirs.prompt_tokens
        assert set(mine.logprobs) == set(choices)
        assert mine.best == theirs.best
    worst = max(abs(mine.logprobs[c] - theirs.logprobs[c]) for mine, theirs in zip(ours, reference) for c in choices)
    print(f"\nlargest log-probability difference, vLLM vs transformers: {worst:.2e}")
    assert worst <= LOGPROB_TOLERANCE


def test_stops_at_the_checkpoints_eos_like_transformers(tmp_path, tiny_qwen_path, scene_images):
    """A copy of the checkpoint whose EOS list holds a token the model does emit: both engines stop
    there and count the stop token alike."""
    from selfrevision.engines.transformers_engine import TransformersEngine

    requests = varied_requests(scene_images)[:4]
    copy = tmp_path / "model"
    shutil.copytree(tiny_qwen_path, copy)
    hf_config = vllm_model_config(str(copy), engine="transformers")
    with TransformersEngine(hf_config) as hf:
        emitted = hf.tokenizer(hf.generate(requests[:1])[0].text, add_special_tokens=False)["input_ids"]
    config_path = copy / "generation_config.json"
    config = json.loads(config_path.read_text())
    config["eos_token_id"] = [*config["eos_token_id"], emitted[min(2, len(emitted) - 1)]]
    config_path.write_text(json.dumps(config))
    with TransformersEngine(hf_config) as hf:
        reference = hf.generate(requests)
    ours = generate_in_fresh_process(vllm_model_config(str(copy)), requests)
    assert any(g.finish_reason == "stop" for g in reference)
    assert [(g.text, g.completion_tokens, g.finish_reason) for g in ours] == [
        (g.text, g.completion_tokens, g.finish_reason) for g in reference]


def test_seeded_sampling_does_not_depend_on_batch_mates(vllm_engine, scene_images):
    seeded = chat(image_part(scene_images[0]), "Tidy up.", temperature=1.0, top_p=0.9, seed=7)
    others = [chat(image_part(scene_images[1]), f"Task {i}", temperature=1.0, seed=i) for i in range(3)]
    alone = vllm_engine.generate([seeded])[0].text
    assert vllm_engine.generate([*others, seeded])[3].text == alone
    other_seed = chat(image_part(scene_images[0]), "Tidy up.", temperature=1.0, top_p=0.9, seed=8)
    assert vllm_engine.generate([other_seed])[0].text != alone, "another seed should sample another text"


def test_one_bad_request_does_not_sink_the_batch(vllm_engine, hf_engine, scene_images):
    good = varied_requests(scene_images)[:3]
    too_long = chat(image_part(scene_images[0]), "block " * 2000)
    not_an_image = chat({"type": "image", "image": "not a picture", "key": "k"}, "Go.")
    results = vllm_engine.generate([good[0], too_long, good[1], not_an_image, good[2]])
    assert [r.finish_reason == "error" for r in results] == [False, True, False, True, False]
    assert "maximum context length" in results[1].error
    assert [r.text for r in results[::2]] == [g.text for g in hf_engine.generate(good)]


def test_prefix_cache_shares_an_examples_image_and_text(vllm_engine, hf_engine, scene_images):
    """Successive calls about one image (same key) skip the prefill of every full KV block they share
    with an earlier call, image included; a fresh key per call shares nothing from the image on."""

    def hits_of(requests) -> int:
        vllm_engine.reset_prefix_cache()
        before = vllm_engine.prefix_cache_stats()["hits"]
        for request in requests:  # one after another, as the loop's successive stages are
            vllm_engine.generate([request])
        return vllm_engine.prefix_cache_stats()["hits"] - before

    image = scene_images[0]
    stages = ["Make a plan.", "Critique the plan.", "Revise the plan.", "Is plan 2 better?"]
    same_key = [chat(image_part(image, key="scene-0"), s, max_tokens=2) for s in stages]
    # The prompts vLLM runs (the greedy test shows they are the transformers engine's, expanded).
    prompts = [hf_engine.encode(r).input_ids for r in same_key]
    block = CPU_SETTINGS["block_size"]
    expected = sum(
        max(len(os.path.commonprefix([prompts[i], prompts[j]])) for j in range(i)) // block * block
        for i in range(1, len(prompts))
    )
    assert expected >= (len(stages) - 1) * block, "the shared prefix should span at least a block"
    assert hits_of(same_key) == expected
    fresh_keys = [chat(image_part(image, key=f"scene-0#{i}"), s, max_tokens=2) for i, s in enumerate(stages)]
    assert hits_of(fresh_keys) < expected


def test_build_engine_refuses_a_device_the_vllm_build_lacks(tiny_qwen_path):
    from selfrevision.engines import build_engine

    with pytest.raises(EngineError, match="vllm.device"):
        build_engine(vllm_model_config(tiny_qwen_path, vllm={"device": "cuda"}))


@pytest.mark.slow
@pytest.mark.parametrize("family", ["qwen2_vl", "gemma3"])
def test_other_families_generate_as_with_transformers(family, request, scene_images):
    from selfrevision.engines.transformers_engine import TransformersEngine

    path = request.getfixturevalue({"qwen2_vl": "tiny_qwen2_path", "gemma3": "tiny_gemma_path"}[family])
    requests = varied_requests(scene_images)
    with TransformersEngine(vllm_model_config(path, engine="transformers")) as hf:
        reference = hf.generate(requests)
    ours = generate_in_fresh_process(vllm_model_config(path), requests)
    assert [(g.text, g.prompt_tokens, g.finish_reason) for g in ours] == [
        (g.text, g.prompt_tokens, g.finish_reason) for g in reference]


def test_a_lora_merged_export_generates_as_with_transformers(tmp_path, tiny_qwen_path, scene_images):
    """The train job's LoRA export (the adapter merged into its base model, by its own merge) is a
    checkpoint vLLM loads as is: greedy outputs equal the transformers engine's on it, and differ from
    the base model's (the adapter changed the weights). The merge runs in the main environment,
    which has PEFT (``SELFREVISION_MAIN_PYTHON``, default ``.venv/bin/python``)."""
    from selfrevision.engines.transformers_engine import TransformersEngine

    merged = tmp_path / "merged"
    python = os.environ.get("SELFREVISION_MAIN_PYTHON", str(REPO_ROOT / ".venv" / "bin" / "python"))
    subprocess.run([python, "tests/support/merged_lora.py", tiny_qwen_path, str(merged)], cwd=REPO_ROOT, check=True,
                   timeout=300, capture_output=True)
    requests = varied_requests(scene_images)[:4]
    with TransformersEngine(vllm_model_config(str(merged), engine="transformers")) as hf:
        reference = hf.generate(requests)
    with TransformersEngine(vllm_model_config(tiny_qwen_path, engine="transformers")) as hf:
        base = hf.generate(requests)
    ours = generate_in_fresh_process(vllm_model_config(str(merged)), requests)
    assert [g.text for g in ours] == [g.text for g in reference]
    assert [g.text for g in reference] != [g.text for g in base]
