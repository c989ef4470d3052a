"""The transformers engine on tiny Qwen2.5-VL, Qwen2-VL and Gemma 3 models, in fp32 on CPU."""

from __future__ import annotations

import asyncio
import io
import uuid

import pytest
import torch
from PIL import Image

from selfrevision.config.schema import ModelConfig
from selfrevision.engines import (
    ChatRequest,
    EngineError,
    SamplingParams,
    build_engine,
    image_part,
    images_in,
    user_message,
)
from selfrevision.engines.image_cache import ImageCache, fit_pixel_budget
from selfrevision.engines.transformers_engine import TransformersEngine

FAMILY_PATHS = {"qwen2_5_vl": "tiny_qwen_path", "qwen2_vl": "tiny_qwen2_path", "gemma3": "tiny_gemma_path"}
SYSTEM = {"role": "system", "content": "You are a careful robot planner."}


@pytest.fixture(scope="module", params=sorted(FAMILY_PATHS))
def engine(request) -> TransformersEngine:
    path = request.getfixturevalue(FAMILY_PATHS[request.param])
    with build_engine(ModelConfig(path=path, batch_size=3)) as built:
        yield built


def chat(*parts, max_tokens: int = 6, **sampling) -> ChatRequest:
    return ChatRequest([SYSTEM, user_message(*parts)], SamplingParams(max_tokens=max_tokens, **sampling))


def mixed_requests(images, max_tokens: int = 6) -> list[ChatRequest]:
    """Prompts of different lengths, with one, two or no images: rows of a batch need padding."""
    return [
        chat(image_part(images[0]), "Tidy the table.", max_tokens=max_tokens),
        chat(image_part(images[1]), "Put the blue block in the basket, then close the lid.",
             max_tokens=max_tokens),
        chat("No image in this one: list three steps to water the plants.", max_tokens=max_tokens),
        chat(image_part(images[2]), image_part(images[3]), "Compare both scenes.", max_tokens=max_tokens),
        chat(image_part(images[3]), "Go.", max_tokens=max_tokens),
    ]


def unreadable_image(tmp_path) -> Image.Image:
    """A PNG cut in half: it opens lazily, and fails when decoded."""
    buffer = io.BytesIO()
    Image.effect_noise((64, 64), 40).convert("RGB").save(buffer, format="PNG")
    path = tmp_path / "truncated.png"
    path.write_bytes(buffer.getvalue()[: len(buffer.getvalue()) // 2])
    return Image.open(path)


def test_loads_in_eval_mode_fp32_on_cpu(engine):
    assert isinstance(engine, TransformersEngine)
    assert engine.model.dtype == torch.float32 and not engine.model.training


def test_cached_image_path_gives_the_processors_exact_inputs(engine, scene_images):
    """input_ids, masks, modality ids and pixel tensors equal ``processor(text=..., images=...)``."""
    requests = [r for r in mixed_requests(scene_images) if "No image" not in str(r.messages)]
    ours = engine.model_inputs(requests)
    processor = engine.processor
    texts = [processor.apply_chat_template(r.messages, tokenize=False, add_generation_prompt=True)
             for r in requests]
    budget = engine.images.max_pixels, engine.images.min_pixels
    images = [[fit_pixel_budget(part["image"], *budget) for part in images_in(r.messages)] for r in requests]
    reference = processor(text=texts, images=images, padding=True, padding_side="left",
                          add_special_tokens=False, return_tensors="pt")
    assert sorted(ours) == sorted(reference.keys())
    for key, value in reference.items():
        assert torch.equal(ours[key], value), key


def test_batched_greedy_equals_one_by_one(engine, scene_images):
    """Left-padded batches (5 requests, chunks of 3) reproduce unbatched greedy decoding exactly in fp32.

    Random weights can put two tokens in a near-tie that padding noise flips; these builds and
    prompts were checked: the smallest top-2 logit gap along the greedy paths is ~6e-4 (Gemma 3)
    to ~3e-2 (Qwen), while padding moves logits by ~1e-6, so equality is expected, not lucky.
    """
    requests = mixed_requests(scene_images, max_tokens=8)
    batched = engine.generate(requests)
    single = [engine.generate([r])[0] for r in requests]
    assert [g.text for g in batched] == [g.text for g in single]
    assert [(g.prompt_tokens, g.completion_tokens, g.finish_reason) for g in batched] == \
        [(g.prompt_tokens, g.completion_tokens, g.finish_reason) for g in single]
    assert all(g.error is None and g.completion_tokens == 8 for g in batched)
    assert len({g.text for g in batched}) > 1  # the model reacts to its input
    # Prompt tokens count the request's own tokens, never padding.
    assert [g.prompt_tokens for g in batched] == [len(engine.encode(r).input_ids) for r in requests]


def greedy_ids(engine, request: ChatRequest, max_tokens: int) -> list[int]:
    """The token ids plain ``model.generate`` picks for one unpadded request."""
    inputs = engine.model_inputs([request])
    with torch.inference_mode():
        out = engine.model.generate(**inputs, max_new_tokens=max_tokens, do_sample=False)
    return out[0, inputs["input_ids"].shape[1]:].tolist()


def test_stop_token_ends_a_row_and_padding_after_it_is_not_counted(engine, scene_images, monkeypatch):
    first, second = mixed_requests(scene_images, max_tokens=8)[:2]
    assert [g.finish_reason for g in engine.generate([first, second])] == ["length", "length"]
    first_ids, second_ids = greedy_ids(engine, first, 8), greedy_ids(engine, second, 8)
    # Declare the first row's 2nd token a stop token: that row stops early and is padded while
    # its batch-mate runs on.
    stop_id = first_ids[1]
    monkeypatch.setattr(engine.model.generation_config, "eos_token_id", [stop_id])
    stopped, other = engine.generate([first, second])
    expected = first_ids.index(stop_id) + 1
    assert (stopped.finish_reason, stopped.completion_tokens) == ("stop", expected)
    assert stopped.text == engine.tokenizer.decode(first_ids[:expected], skip_special_tokens=True)
    other_expected = second_ids.index(stop_id) + 1 if stop_id in second_ids else 8
    assert other.completion_tokens == other_expected
    assert other.finish_reason == ("stop" if stop_id in second_ids else "length")


def test_max_tokens_gives_length(engine, scene_images):
    (generation,) = engine.generate([chat(image_part(scene_images[0]), "Go.", max_tokens=3)])
    assert generation.finish_reason == "length" and generation.completion_tokens == 3


def test_an_unreadable_image_fails_only_its_request(engine, scene_images, tmp_path):
    good = mixed_requests(scene_images)[:2]
    bad = chat(image_part(unreadable_image(tmp_path), key="broken"), "Plan.")
    results = engine.generate([good[0], bad, good[1]])
    assert results[1].finish_reason == "error" and results[1].error and results[1].completion_tokens == 0
    assert [r.text for r in (results[0], results[2])] == [g.text for g in engine.generate(good)]
    with pytest.raises(EngineError, match="request 1"):
        engine.score_choices([good[0], bad], ["yes", "no"])


def test_each_image_is_processed_once_per_key_across_calls(engine, scene_images):
    key = uuid.uuid4().hex
    part = image_part(scene_images[1], key=key)
    before = engine.images.processed
    engine.generate([chat(part, "Critique the plan."), chat(part, "Revise the plan.")])
    engine.generate([chat(part, "Is plan 2 better?")])
    engine.score_choices([chat(part, "Is plan 2 better?")], ["yes", "no"])
    assert engine.images.processed - before == 1
    engine.generate([chat(image_part(scene_images[1], key=key + "-other"), "Plan.")])
    assert engine.images.processed - before == 2


def test_image_cache_is_a_bounded_lru(tiny_qwen_path, scene_images):
    from transformers import AutoProcessor

    cache = ImageCache(AutoProcessor.from_pretrained(tiny_qwen_path), max_pixels=112 * 112, capacity=1)
    a, b = image_part(scene_images[0], key="a"), image_part(scene_images[1], key="b")
    for part in (a, a, b, a):
        entry = cache.get(part)
    assert (cache.processed, cache.hits, len(cache)) == (3, 1, 1)
    assert entry.replacement.count("<|image_pad|>") == entry.tensors["image_grid_thw"].prod() // 4 <= 16
    with pytest.raises(TypeError, match="PIL image"):
        cache.get({"type": "image", "image": "scene.png", "key": "c"})


def test_pixel_budget_keeps_the_aspect_ratio():
    big = fit_pixel_budget(Image.new("P", (3000, 1000)), max_pixels=300 * 100)
    small = fit_pixel_budget(Image.new("LA", (10, 40)), max_pixels=10_000, min_pixels=1600)
    assert big.mode == small.mode == "RGB"
    assert big.size == (300, 100) and small.size == (20, 80)


def test_pixel_budget_returns_an_rgb_image_within_budget_itself():
    rgb = Image.new("RGB", (40, 40), (10, 20, 30))
    assert fit_pixel_budget(rgb, max_pixels=1600, min_pixels=1600) is rgb
    grey = Image.new("L", (40, 40))
    assert fit_pixel_budget(grey, max_pixels=1600) is not grey  # converted, as before
    assert fit_pixel_budget(rgb, max_pixels=1599).size == (39, 39)  # over budget: resized copy


def test_score_choices_agrees_with_a_direct_computation(engine, scene_images):
    requests = mixed_requests(scene_images)[:3]
    choices = ["yes", "no", "Plan 2 is better"]
    scores = engine.score_choices(requests, choices)
    for request, score in zip(requests, scores):
        prompt = engine.encode(request)
        assert score.prompt_tokens == len(prompt.input_ids)
        for choice in choices:
            ids = engine.tokenizer(choice, add_special_tokens=False)["input_ids"]
            inputs = engine.collate([prompt.input_ids + ids], prompt.images)  # one row: no padding
            with torch.inference_mode():
                logits = engine.model(**inputs).logits[0].float()
            logprobs = torch.log_softmax(logits, dim=-1)
            start = len(prompt.input_ids) - 1
            direct = sum(float(logprobs[start + i, token]) for i, token in enumerate(ids))
            assert score.logprobs[choice] == pytest.approx(direct, abs=1e-4)
    assert len(engine.tokenizer("Plan 2 is better", add_special_tokens=False)["input_ids"]) > 1


def test_seeded_sampling_depends_on_the_seed_only_not_on_the_batch(engine, scene_images, monkeypatch):
    """Requests differing only in seed share one generate call (the loop seeds every sampled call),
    and each row draws from its own seed: alone or among other rows, it samples the same text."""
    image = image_part(scene_images[0])
    sampled = [chat(image, "Plan.", max_tokens=5, temperature=1.0, top_p=0.95, seed=s) for s in (7, 7, 8)]
    greedy = chat(image, "Plan.", max_tokens=5)
    calls = []
    original = engine.model.generate
    monkeypatch.setattr(engine.model, "generate", lambda **kw: calls.append(1) or original(**kw))
    first = engine.generate([sampled[0], greedy, sampled[2]])
    assert len(calls) == 2  # one greedy call, one call for both seeds
    again = engine.generate([sampled[1], greedy, sampled[2]])
    assert [g.text for g in first] == [g.text for g in again]
    assert first[0].text != first[2].text != first[1].text
    (alone,) = engine.generate([sampled[2]])
    others = [chat(image_part(scene_images[1]), "Another, longer request to pad.", max_tokens=5,
                   temperature=1.0, top_p=0.95, seed=s) for s in (1, 2)]
    busy = engine.generate([others[0], sampled[2], others[1]])
    assert alone.text == first[2].text == busy[1].text


@pytest.mark.timeout(300)
def test_awaited_calls_are_batched_when_the_model_is_free(engine, scene_images):
    requests = mixed_requests(scene_images)
    expected = [g.text for g in engine.generate(requests)]
    before = len(engine.batcher.batches)

    async def concurrently():
        return await asyncio.gather(*(engine.generate_async(r) for r in requests))

    got = asyncio.run(concurrently())
    sizes = list(engine.batcher.batches)[before:]
    assert [g.text for g in got] == expected
    assert sum(sizes) == len(requests) and max(sizes) == engine.batch_size == 3 and len(sizes) < len(requests)
    scores = asyncio.run(engine.score_choices_async(requests[0], ["yes", "no"]))
    (direct,) = engine.score_choices([requests[0]], ["yes", "no"])
    assert scores.logprobs == pytest.approx(direct.logprobs, abs=1e-5)


def test_empty_choices_are_rejected(engine):
    with pytest.raises(ValueError, match="tokenise to nothing"):
        engine.score_choices([chat("Plan.")], ["yes", ""])
    with pytest.raises(ValueError, match="tokenise to nothing"):
        engine.score_choices([chat("Plan.")], [])
