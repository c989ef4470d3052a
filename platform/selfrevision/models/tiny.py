"""Tiny random-weight checkpoints of the real VLM architectures, built offline in seconds.

Why: tests, the demo and CI must exercise the exact loading, preprocessing and generation code
paths of Qwen2.5-VL, Qwen2-VL and Gemma 3 (``AutoModelForImageTextToText``, the family's
processor, its chat format, vLLM's model classes) without downloading weights. A build here is
a normal ``save_pretrained`` folder: the family's model class with random weights, the family's
processor class (image processor, and for Qwen the video processor transformers 5 requires) and
a small BPE tokenizer trained on a corpus this module writes itself, carrying the family's
special tokens and a chat template in the family's format.

``--size tiny`` keeps every dimension small but legal for vLLM's CPU attention (head size 32).
The real sizes (``3b``/``7b`` for Qwen2.5-VL, ``4b`` for Gemma 3) use the published checkpoint
dimensions with random bf16 weights, for GPU throughput measurements; their tokenizer stays
small, but the model's vocabulary has the real size.

CLI::

    python -m selfrevision.models.tiny --family qwen2_5_vl --out DIR [--size tiny|3b|7b|4b]

``resolve_model_path("tiny:<family>[:<size>]")`` returns a cached build, building it on first use.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tokenizers import Tokenizer, normalizers, pre_tokenizers, trainers
from tokenizers.models import BPE
from transformers import (
    Gemma3Config,
    Gemma3ForConditionalGeneration,
    Gemma3ImageProcessor,
    Gemma3Processor,
    GemmaTokenizer,
    GenerationConfig,
    PretrainedConfig,
    PreTrainedModel,
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2Tokenizer,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
    Qwen2VLImageProcessor,
    Qwen2VLProcessor,
    Qwen2VLVideoProcessor,
)
from transformers.tokenization_utils_base import PreTrainedTokenizerBase

from selfrevision.models.hub_layout import to_hub_layout
from selfrevision.paths import cache_root

# Bump whenever a change here changes what gets built: cached builds are keyed by it.
BUILDER_VERSION = "3"
TINY_PREFIX = "tiny:"
BUILD_INFO_FILE = "selfrevision_build.json"
TOKENIZER_VOCAB_SIZE = 2048

QWEN_SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
GEMMA_BASE_TOKENS = ["<pad>", "<eos>", "<bos>", "<unk>", "<mask>"]
GEMMA_TURN_TOKENS = [
    "<start_of_turn>", "<end_of_turn>", "<start_of_image>", "<end_of_image>", "<image_soft_token>",
]
GEMMA_NEWLINE_RUNS = ["\n", "\n\n", "\n\n\n", "\n\n\n\n"]

# Both templates render OpenAI-style content: a string, or a list of {"type": "text"} and
# {"type": "image"} (or "image_url") parts; an image becomes the family's placeholder, which
# the processor expands into the per-image run of image tokens.
QWEN_CHAT_TEMPLATE = (
    "{%- macro render(content) -%}"
    "{%- if content is string -%}{{ content }}"
    "{%- else -%}{%- for part in content -%}"
    "{%- if part['type'] in ['image', 'image_url'] -%}{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif part['type'] == 'text' -%}{{ part['text'] }}"
    "{%- endif -%}{%- endfor -%}{%- endif -%}"
    "{%- endmacro -%}"
    "{%- if messages[0]['role'] != 'system' -%}"
    "{{ '<|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n' }}"
    "{%- endif -%}"
    "{%- for message in messages -%}"
    "{{ '<|im_start|>' + message['role'] + '\\n' + render(message['content']) + '<|im_end|>\\n' }}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{ '<|im_start|>assistant\\n' }}{%- endif -%}"
)
GEMMA_CHAT_TEMPLATE = (
    "{%- macro render(content) -%}"
    "{%- if content is string -%}{{ content | trim }}"
    "{%- else -%}{%- for part in content -%}"
    "{%- if part['type'] in ['image', 'image_url'] -%}{{ '<start_of_image>' }}"
    "{%- elif part['type'] == 'text' -%}{{ part['text'] | trim }}"
    "{%- endif -%}{%- endfor -%}{%- endif -%}"
    "{%- endmacro -%}"
    "{{ bos_token }}"
    "{%- if messages[0]['role'] == 'system' -%}"
    "{%- set system_prefix = render(messages[0]['content']) + '\\n\\n' -%}"
    "{%- set turns = messages[1:] -%}"
    "{%- else -%}{%- set system_prefix = '' -%}{%- set turns = messages -%}{%- endif -%}"
    "{%- for message in turns -%}"
    "{{ '<start_of_turn>' + ('model' if message['role'] == 'assistant' else message['role']) + '\\n' }}"
    "{%- if loop.first -%}{{ system_prefix }}{%- endif -%}"
    "{{ render(message['content']) + '<end_of_turn>\\n' }}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{ '<start_of_turn>model\\n' }}{%- endif -%}"
)


# --------------------------------------------------------------------------- corpus / tokenizer

_ROBOT_VERBS = [
    "pick up", "place", "move to", "open", "close", "grasp", "release", "push", "pull", "rotate",
    "lift", "lower", "slide", "pour", "wipe", "turn on", "turn off", "put down", "align", "insert",
    "approach", "locate", "scan", "stack", "unstack", "fold", "carry", "hand over", "check", "wait for",
    "unplug", "plug in", "fill", "empty", "sort", "measure", "cut", "squeeze", "shake", "flip",
    "arrange", "inspect", "remove", "replace", "tighten", "loosen", "sweep", "water", "hang", "unfold",
]
_OBJECTS = [
    "red block", "blue block", "green cup", "mug", "plate", "bowl", "sponge", "towel", "drawer",
    "cabinet door", "fridge", "microwave", "kettle", "bottle", "apple", "banana", "knife", "spoon",
    "book", "laptop", "box", "basket", "chair", "lamp", "remote", "shoe", "jacket", "trash can",
    "dish rack", "faucet", "lid", "pan", "cutting board", "glass", "shelf", "table", "counter", "sink",
    "screwdriver", "hammer", "wrench", "keyboard", "monitor", "phone", "charger", "pillow", "blanket",
    "toothbrush", "soap", "sponge holder", "oven", "toaster", "blender", "coffee machine", "teapot",
    "vase", "flower pot", "watering can", "broom", "dustpan", "vacuum cleaner", "mop", "bucket",
    "notebook", "pencil", "scissors", "tape", "stapler", "folder", "envelope", "package", "crate",
]
_PLACES = [
    "on the table", "into the sink", "on the counter", "inside the drawer", "on the shelf",
    "next to the plate", "in the basket", "under the lamp", "on the left", "on the right",
    "in front of the robot", "behind the box", "near the window", "on the stove", "in the cabinet",
]
_CRITIQUE = [
    "The plan does not mention the {o} visible in the image.",
    "Step {n} is vague: it should say where the {o} is.",
    "The plan skips checking that the {o} is reachable.",
    "The order of steps {n} and {m} should be swapped.",
    "The plan is complete and grounded in the scene.",
    "Add a step to {v} the {o} before moving on.",
    "The revised plan is better than the original plan.",
]
_DETAILS = [
    "carefully", "slowly", "with the left gripper", "with the right gripper", "using both arms",
    "until it clicks", "without spilling", "gently", "firmly", "twice", "to avoid the obstacle",
    "after wiping it", "before closing it", "so that it is upright", "at a safe height",
]
_ADJECTIVES = [
    "small", "large", "white", "black", "yellow", "wooden", "metal", "plastic", "glass", "empty",
    "full", "dirty", "clean", "open", "closed", "heavy", "light", "round", "square", "tall",
]
_SCENES = [
    "kitchen", "living room", "bedroom", "bathroom", "office", "garage", "garden", "laboratory",
    "warehouse", "workshop", "classroom", "hallway", "dining room", "laundry room", "balcony",
]
_OBSERVATIONS = [
    "The image shows a {a} {o} {p} in the {s}.",
    "There is a {a} {o} and a {o2} {p}.",
    "The {o} is partly hidden behind the {o2}.",
    "I can see {n} objects on the {o2}, including a {a} {o}.",
    "The robot stands near the {o} in the {s}, facing the {o2}.",
    "Before starting, the robot should make sure the {o} is within reach.",
    "Finally, return to the starting position and report that the task is done.",
]
_REQUESTS = [
    "Can you {v} the {o} for me?",
    "Please tidy up the {o}.",
    "I want to make breakfast, help me.",
    "Clean the {o} {p}.",
    "Put the {o} {p}.",
    "Is Plan 2 better than Plan 1? Answer yes or no.",
]


def planning_corpus(n_plans: int = 600, seed: int = 1234) -> list[str]:
    """Deterministic robot-planning English (plans, critiques, requests) to train the tokenizer on.

    Fixed content keeps tokenizers identical across builds. Text outside it still round-trips:
    Qwen's tokenizer is byte-level and Gemma's falls back to byte tokens.
    """
    rng = random.Random(seed)
    texts: list[str] = []
    for _ in range(n_plans):
        steps = []
        for i in range(1, rng.randint(3, 7) + 1):
            verb, obj, place = rng.choice(_ROBOT_VERBS), rng.choice(_OBJECTS), rng.choice(_PLACES)
            adjective, detail = rng.choice(_ADJECTIVES), rng.choice(_DETAILS)
            steps.append(f"{i}. {verb.capitalize()} the {adjective} {obj} {place} {detail}.")
        texts.append("<plan>\n" + "\n".join(steps) + "\n</plan>")
        fill = dict(
            o=rng.choice(_OBJECTS), v=rng.choice(_ROBOT_VERBS), p=rng.choice(_PLACES),
            n=rng.randint(1, 9), m=rng.randint(1, 9),
        )
        texts.append("<critic>" + rng.choice(_CRITIQUE).format(**fill) + "</critic>")
        texts.append(rng.choice(_REQUESTS).format(**fill))
        texts.append(rng.choice(_OBSERVATIONS).format(
            a=rng.choice(_ADJECTIVES), o2=rng.choice(_OBJECTS), s=rng.choice(_SCENES), **fill))
        verdict = {"Plan": steps[:2], "Overall": rng.choice("AB"), "Score": rng.randint(0, 100)}
        texts.append(json.dumps(verdict))
    texts.extend(["yes", "no", "Yes", "No", "Plan 1", "Plan 2", "Tie"])
    return texts


def _train_bpe(normalizer, pre_tokenizer, vocab_size: int, **trainer_kwargs) -> tuple[dict[str, int], list]:
    """Train a BPE on the planning corpus with the family's normalisation; return (vocab, merges)."""
    tokenizer = Tokenizer(BPE())
    tokenizer.normalizer = normalizer
    tokenizer.pre_tokenizer = pre_tokenizer
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, show_progress=False, **trainer_kwargs)
    tokenizer.train_from_iterator(planning_corpus(), trainer=trainer)
    model = json.loads(tokenizer.to_str())["model"]
    return model["vocab"], [tuple(m) for m in model["merges"]]


def qwen_tokenizer(chat_template: str = QWEN_CHAT_TEMPLATE) -> Qwen2Tokenizer:
    """A byte-level BPE in ``Qwen2Tokenizer``'s own pipeline; special tokens follow the vocab, as in Qwen."""
    pipeline = Qwen2Tokenizer().backend_tokenizer
    vocab, merges = _train_bpe(
        pipeline.normalizer,
        pipeline.pre_tokenizer,
        TOKENIZER_VOCAB_SIZE - len(QWEN_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    return Qwen2Tokenizer(
        vocab=vocab,
        merges=merges,
        extra_special_tokens=QWEN_SPECIAL_TOKENS[1:],
        chat_template=chat_template,
    )


def gemma_tokenizer(chat_template: str = GEMMA_CHAT_TEMPLATE) -> GemmaTokenizer:
    """A SentencePiece-style BPE (``▁`` for spaces, byte fallback) laid out like Gemma's vocabulary."""
    learned, merges = _train_bpe(
        normalizers.Replace(" ", "▁"),
        # Learn merges inside words only, like SentencePiece; GemmaTokenizer applies them to whole text.
        pre_tokenizers.Split("▁", behavior="merged_with_next"),
        TOKENIZER_VOCAB_SIZE - len(GEMMA_BASE_TOKENS) - len(GEMMA_TURN_TOKENS) - len(GEMMA_NEWLINE_RUNS) - 256,
    )
    vocab = {token: i for i, token in enumerate(GEMMA_BASE_TOKENS + GEMMA_TURN_TOKENS)}
    vocab.update({f"<0x{b:02X}>": len(vocab) + b for b in range(256)})
    for token, _ in sorted(learned.items(), key=lambda kv: kv[1]):
        vocab.setdefault(token, len(vocab))
    # Runs of newlines are single tokens in Gemma's vocabulary, and merged before anything else:
    # the image sequence is "\n\n<start_of_image>...<end_of_image>\n\n", and vLLM's Gemma 3
    # processor looks these tokens up to join it with the newlines around it.
    for run in GEMMA_NEWLINE_RUNS:
        vocab.setdefault(run, len(vocab))
    newline_merges = [("\n", "\n"), ("\n\n", "\n"), ("\n\n", "\n\n")]
    return GemmaTokenizer(
        vocab=vocab,
        merges=newline_merges + [m for m in merges if m not in newline_merges],
        add_bos_token=True,
        extra_special_tokens=GEMMA_TURN_TOKENS,
        boi_token="<start_of_image>",
        eoi_token="<end_of_image>",
        image_token="<image_soft_token>",
        chat_template=chat_template,
    )


# --------------------------------------------------------------------------- configs

def _padded_vocab(tokenizer: PreTrainedTokenizerBase, multiple: int = 128) -> int:
    return -(-len(tokenizer) // multiple) * multiple


# Published text/vision dimensions of the real checkpoints (Qwen2.5-VL-3B/7B-Instruct, gemma-3-4b-it).
_QWEN25_TEXT = {
    # A wider init than Qwen's 0.02: at 0.02 the tiny tied-embedding model only echoes its last input token.
    "tiny": dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, mrope_section=[4, 6, 6], tie_word_embeddings=True,
                 initializer_range=0.05),
    "3b": dict(hidden_size=2048, intermediate_size=11008, num_hidden_layers=36, num_attention_heads=16,
               num_key_value_heads=2, mrope_section=[16, 24, 24], tie_word_embeddings=True,
               vocab_size=151936),
    "7b": dict(hidden_size=3584, intermediate_size=18944, num_hidden_layers=28, num_attention_heads=28,
               num_key_value_heads=4, mrope_section=[16, 24, 24], tie_word_embeddings=False,
               vocab_size=152064),
}
_QWEN25_VISION = {
    "tiny": dict(depth=2, hidden_size=64, intermediate_size=128, num_heads=2, fullatt_block_indexes=[1]),
    "3b": dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16,
               fullatt_block_indexes=[7, 15, 23, 31]),
    "7b": dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16,
               fullatt_block_indexes=[7, 15, 23, 31]),
}
_GEMMA3_TEXT = {
    "tiny": dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, head_dim=32, query_pre_attn_scalar=32, sliding_window=128,
                 layer_types=["sliding_attention", "full_attention"]),
    "4b": dict(hidden_size=2560, intermediate_size=10240, num_hidden_layers=34, num_attention_heads=8,
               num_key_value_heads=4, head_dim=256, query_pre_attn_scalar=256, sliding_window=1024,
               vocab_size=262208),
}
_GEMMA3_VISION = {
    "tiny": dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=2,
                 patch_size=8, image_size=64),
    "4b": dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
               patch_size=14, image_size=896),
}
_GEMMA3_MM_TOKENS = {"tiny": 16, "4b": 256}


def _qwen_config(config_cls: type[PretrainedConfig], size: str, tokenizer) -> PretrainedConfig:
    text = dict(_QWEN25_TEXT[size])
    mrope_section = text.pop("mrope_section")
    tie = text.pop("tie_word_embeddings")
    ids = dict(
        bos_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
        eos_token_id=tokenizer.convert_tokens_to_ids("<|im_end|>"),
        pad_token_id=tokenizer.convert_tokens_to_ids("<|endoftext|>"),
    )
    text_config = dict(
        vocab_size=_padded_vocab(tokenizer), max_position_embeddings=128000, rms_norm_eps=1e-6,
        rope_parameters={"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": mrope_section},
        **ids,
    ) | text
    out_hidden = text_config["hidden_size"]
    if config_cls is Qwen2_5_VLConfig:
        vision_config = dict(
            out_hidden_size=out_hidden, patch_size=14, spatial_merge_size=2, temporal_patch_size=2,
            window_size=112, tokens_per_second=2, hidden_act="silu", **_QWEN25_VISION[size],
        )
    else:
        # Qwen2-VL's vision tower: ``embed_dim`` wide, projected to the text width (``hidden_size``).
        vision_config = dict(depth=2, embed_dim=64, hidden_size=out_hidden, num_heads=2, mlp_ratio=2,
                             patch_size=14, spatial_merge_size=2, temporal_patch_size=2)
    return config_cls(
        text_config=text_config,
        vision_config=vision_config,
        image_token_id=tokenizer.convert_tokens_to_ids("<|image_pad|>"),
        video_token_id=tokenizer.convert_tokens_to_ids("<|video_pad|>"),
        vision_start_token_id=tokenizer.convert_tokens_to_ids("<|vision_start|>"),
        vision_end_token_id=tokenizer.convert_tokens_to_ids("<|vision_end|>"),
        tie_word_embeddings=tie,
        **ids,
    )


def _gemma_config(size: str, tokenizer) -> Gemma3Config:
    ids = dict(
        bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.convert_tokens_to_ids("<end_of_turn>"),
        pad_token_id=tokenizer.pad_token_id,
    )
    text_config = dict(
        vocab_size=_padded_vocab(tokenizer), max_position_embeddings=131072, rms_norm_eps=1e-6,
        rope_parameters={
            "full_attention": {"rope_type": "linear", "factor": 8.0, "rope_theta": 1000000.0},
            "sliding_attention": {"rope_type": "default", "rope_theta": 10000.0},
        },
        **ids,
    ) | _GEMMA3_TEXT[size]
    vision_config = dict(model_type="siglip_vision_model", vision_use_head=False, layer_norm_eps=1e-6,
                         **_GEMMA3_VISION[size])
    return Gemma3Config(
        text_config=text_config,
        vision_config=vision_config,
        mm_tokens_per_image=_GEMMA3_MM_TOKENS[size],
        boi_token_index=tokenizer.boi_token_id,
        eoi_token_index=tokenizer.convert_tokens_to_ids(tokenizer.eoi_token),
        image_token_index=tokenizer.image_token_id,
        **ids,
    )


# --------------------------------------------------------------------------- processors

_CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
_CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
# Tiny Qwen builds cap images at 224x224 pixels (~64 visual tokens); real sizes keep Qwen's budget.
_QWEN_PIXELS = {
    "tiny": (56 * 56, 224 * 224), "3b": (56 * 56, 28 * 28 * 16384), "7b": (56 * 56, 28 * 28 * 16384),
}


def _qwen_processor(processor_cls, size: str, tokenizer):
    min_pixels, max_pixels = _QWEN_PIXELS[size]
    pixels = dict(min_pixels=min_pixels, max_pixels=max_pixels, patch_size=14, temporal_patch_size=2,
                  merge_size=2, image_mean=_CLIP_MEAN, image_std=_CLIP_STD)
    return processor_cls(
        image_processor=Qwen2VLImageProcessor(**pixels),
        tokenizer=tokenizer,
        video_processor=Qwen2VLVideoProcessor(**pixels),
        chat_template=tokenizer.chat_template,
    )


def _gemma_processor(size: str, tokenizer) -> Gemma3Processor:
    side = _GEMMA3_VISION[size]["image_size"]
    image_processor = Gemma3ImageProcessor(
        size={"height": side, "width": side}, image_mean=[0.5] * 3, image_std=[0.5] * 3,
        do_pan_and_scan=False,
    )
    return Gemma3Processor(
        image_processor=image_processor, tokenizer=tokenizer, chat_template=tokenizer.chat_template,
        image_seq_length=_GEMMA3_MM_TOKENS[size],
    )


# --------------------------------------------------------------------------- families

@dataclass(frozen=True)
class Family:
    """How to build one architecture: its tokenizer, config, processor and model class."""

    model_cls: type[PreTrainedModel]
    sizes: tuple[str, ...]
    tokenizer: Callable[[], PreTrainedTokenizerBase]
    config: Callable[[str, PreTrainedTokenizerBase], PretrainedConfig]
    processor: Callable[[str, PreTrainedTokenizerBase], object]
    stop_tokens: tuple[str, ...]


FAMILIES: dict[str, Family] = {
    "qwen2_5_vl": Family(
        Qwen2_5_VLForConditionalGeneration, ("tiny", "3b", "7b"), qwen_tokenizer,
        lambda size, tok: _qwen_config(Qwen2_5_VLConfig, size, tok),
        lambda size, tok: _qwen_processor(Qwen2_5_VLProcessor, size, tok),
        ("<|im_end|>", "<|endoftext|>"),
    ),
    "qwen2_vl": Family(
        Qwen2VLForConditionalGeneration, ("tiny",), qwen_tokenizer,
        lambda size, tok: _qwen_config(Qwen2VLConfig, size, tok),
        lambda size, tok: _qwen_processor(Qwen2VLProcessor, size, tok),
        ("<|im_end|>", "<|endoftext|>"),
    ),
    "gemma3": Family(
        Gemma3ForConditionalGeneration, ("tiny", "4b"), gemma_tokenizer, _gemma_config, _gemma_processor,
        ("<end_of_turn>", "<eos>"),
    ),
}


def _family(name: str, size: str) -> Family:
    if name not in FAMILIES:
        raise ValueError(f"unknown tiny model family {name!r}; choose from {sorted(FAMILIES)}")
    family = FAMILIES[name]
    if size not in family.sizes:
        raise ValueError(f"family {name!r} has sizes {list(family.sizes)}, not {size!r}")
    return family


def model_config(family: str, size: str = "tiny") -> PretrainedConfig:
    """The model config a build of ``family``/``size`` uses (cheap: trains only the tokenizer)."""
    spec = _family(family, size)
    return spec.config(size, spec.tokenizer())


def build_tiny_model(family: str, out_dir: str | os.PathLike, size: str = "tiny", seed: int = 0) -> Path:
    """Build a random-weight ``family`` checkpoint with processor and tokenizer into ``out_dir``.

    The same ``seed`` gives identical weights and tokenizer. Real sizes are built in bf16 on the
    GPU when one is present (initialising billions of weights on CPU takes minutes).
    """
    spec = _family(family, size)
    out = Path(out_dir)
    tokenizer = spec.tokenizer()
    config = spec.config(size, tokenizer)
    tiny = size == "tiny"
    dtype = torch.float32 if tiny else torch.bfloat16
    device = "cuda" if not tiny and torch.cuda.is_available() else "cpu"
    torch.manual_seed(seed)
    with torch.device(device):
        model = spec.model_cls._from_config(config, dtype=dtype)
    stop_ids = [tokenizer.convert_tokens_to_ids(t) for t in spec.stop_tokens]
    model.generation_config = GenerationConfig(
        bos_token_id=config.text_config.bos_token_id, eos_token_id=stop_ids,
        pad_token_id=tokenizer.pad_token_id, do_sample=False,
    )
    model.save_pretrained(out)
    if device == "cuda":  # hand the GPU memory back: an engine loading the checkpoint next (vLLM) counts it as taken
        del model
        torch.cuda.empty_cache()
    to_hub_layout(out)  # weight names as in the published checkpoints, which vLLM's loaders expect
    spec.processor(size, tokenizer).save_pretrained(out)
    build_info = {"family": family, "size": size, "seed": seed, "builder_version": BUILDER_VERSION}
    (out / BUILD_INFO_FILE).write_text(json.dumps(build_info, indent=2) + "\n")
    return out


# --------------------------------------------------------------------------- cache

def parse_tiny_path(path: str) -> tuple[str, str]:
    """``tiny:<family>[:<size>]`` -> (family, size)."""
    family, _, size = path[len(TINY_PREFIX):].partition(":")
    _family(family, size or "tiny")
    return family, size or "tiny"


def resolve_model_path(path: str) -> str:
    """Map ``tiny:<family>[:<size>]`` to a built folder in the cache; other paths pass through.

    Builds go to a temporary folder beside the final one and are renamed into place, so a
    folder under its final name is always complete and two racing processes both end up
    using one of the builds. The name carries the builder version, so changing the builder
    rebuilds instead of reusing stale files.
    """
    if not path.startswith(TINY_PREFIX):
        return path
    family, size = parse_tiny_path(path)
    root = cache_root() / "tiny-models"
    final = root / f"{family}-{size}-seed0-v{BUILDER_VERSION}"
    if final.is_dir():
        return str(final)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}-", dir=root))
    staging.chmod(0o755)  # mkdtemp makes it private; the cache may be shared by several users
    try:
        build_tiny_model(family, staging, size=size)
        try:
            staging.rename(final)
        except OSError:
            if not final.is_dir():  # not a lost race: a real failure
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return str(final)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--family", required=True, choices=sorted(FAMILIES))
    parser.add_argument("--out", required=True, help="output folder (created)")
    sizes = sorted(set(itertools.chain(*(family.sizes for family in FAMILIES.values()))))
    parser.add_argument("--size", default="tiny", choices=sizes)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        out = build_tiny_model(args.family, args.out, size=args.size, seed=args.seed)
    except ValueError as err:
        parser.error(str(err))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
