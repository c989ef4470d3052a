"""Distill rows -> prompt/completion examples -> model batches whose loss covers only the plan.

The driver reads the distill shards once (:func:`load_splits`): it keeps rows by the configured
rule, drops duplicates and rows without a usable image, holds out the dev set (by a stable hash,
or by the published code's pandas draw) and turns each row into a flat example (system prompt,
user text, completion, where the image is). The workers get these small records through Ray's
object store and decode images only in the collator, batch by batch, so no worker holds a data
set's worth of pixels or re-reads the shards' large trace column.

:class:`PlanCollator` renders each example with the model's own chat template through TRL's
vision-language collator in prompt-completion mode, which already sets every prompt position
(system prompt, image tokens, request, the assistant header) and every pad position to -100,
and caps the completion at ``max_completion_tokens`` and the whole example at ``max_length``.
With ``target_format=main_sft`` it builds examples as main_sft.py did: the conversation
tokenized at once (TRL's conversational mode) and the loss on the tokens after as many as the
prompt alone tokenizes to, so a token the tokenizer merges across the prompt's end stays masked.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from selfrevision.data.images import load_image
from selfrevision.distill.records import shard_columns
from selfrevision.engines.image_cache import fit_pixel_budget
from selfrevision.errors import ConfigError
from selfrevision.io import list_shards, read_shards, shard_schema
from selfrevision.io.filesystems import join_uri
from selfrevision.prompts import PromptTemplate, get_prompt, system_prompt_text
from selfrevision.train.config import TrainConfig, TrainDataConfig
from selfrevision.train.exported import export_origin, read_export

IGNORE_INDEX = -100
# The distill shard columns examples are built from, and those without which a shard is no distill output.
SHARD_COLUMNS = shard_columns("example_id", "image_path", "image_bytes", "request", "strategy", "p0", "final_plan",
                              "improved", "error")
REQUIRED_COLUMNS = shard_columns("example_id", "request", "final_plan", "error")
# Per-token tensors of a batch: [batch, sequence] and cut together when completions are capped.
SEQUENCE_KEYS = ("input_ids", "attention_mask", "labels", "token_type_ids", "mm_token_type_ids")


@dataclass(frozen=True)
class PromptSpec:
    """How an example is put to the model; saved with every checkpoint so evaluation asks the same way."""

    prompt_format: str
    system_prompt: str
    prompt_id: str | None
    wrap_plan_tags: bool
    template: PromptTemplate | None = None
    target_format: str = "plan"

    def user_text(self, request: str) -> str:
        """The user turn's text; the request is stripped, as main_sft.py stripped it (the evaluate
        job's checkpoint sources strip it too)."""
        request = request.strip()
        return self.template.render(user_input=request) if self.template else request

    def completion(self, plan: str) -> str:
        if self.target_format == "main_sft":
            return main_sft_steps(plan)
        plan = plan.strip()
        if self.wrap_plan_tags and not plan.startswith("<plan>"):
            return f"<plan>\n{plan}\n</plan>"
        return plan

    def metadata(self) -> dict[str, Any]:
        return {"prompt_format": self.prompt_format, "system_prompt": self.system_prompt,
                "prompt_id": self.prompt_id, "wrap_plan_tags": self.wrap_plan_tags}


def main_sft_steps(plan: str) -> str:
    """main_sft.py's target text (its ``normalize_steps``): "|"-separated steps one per line, each
    stripped; of a text with exactly one blank line, only the part after it."""
    if "|" in plan:
        plan = "\n".join(step.strip() for step in plan.split("|"))
    if plan.count("\n\n") == 1:
        plan = plan.split("\n\n")[1]
    return plan


def prompt_spec(cfg: TrainDataConfig) -> PromptSpec:
    system = system_prompt_text(cfg.system_prompt) or ""
    if cfg.prompt_format == "bare_request":
        return PromptSpec("bare_request", system, None, bool(cfg.wrap_plan_tags), target_format=cfg.target_format)
    template = get_prompt(cfg.planning_prompt)
    if template.fields != ("user_input",):
        raise ConfigError(f"data.planning_prompt: {template.id} must take exactly one field, user_input "
                          f"(it takes {list(template.fields)})")
    wrap = True if cfg.wrap_plan_tags is None else cfg.wrap_plan_tags
    return PromptSpec("planning_instruction", system, template.id, wrap, template, cfg.target_format)


def chat_messages(example: dict[str, Any], completion_suffix: str = "") -> tuple[list[dict], list[dict]]:
    """TRL's conversational prompt/completion for one example; the image part is filled by TRL."""
    prompt = [{"role": "system", "content": example["system"]}] if example["system"] else []
    prompt.append({"role": "user", "content": [{"type": "image"}, {"type": "text", "text": example["user"]}]})
    return prompt, [{"role": "assistant", "content": example["completion"] + completion_suffix}]


# --------------------------------------------------------------------------- rows -> splits

def resolve_shards(input_uri: str | None, model_name: str) -> str:
    """The shard folder: ``input`` itself, or ``<input>/<model_name>/shards`` of a distill run (a local
    one made absolute: the Ray Train workers, which record it in W&B, run in their own folder)."""
    if not input_uri:
        raise ConfigError("input: set input=<distill run folder> (or its <model>/shards folder)")
    if list_shards(input_uri):
        return _absolute(input_uri)
    nested = join_uri(input_uri, model_name, "shards")
    if list_shards(nested):
        return _absolute(nested)
    raise ConfigError(f"input {input_uri!r}: no part-*.parquet shards there nor in {nested!r} "
                      "(set data.source_model to the distilled model's name)")


def _absolute(uri: str) -> str:
    return uri if "://" in uri else str(Path(uri).resolve())


def dev_rank(example_id: str, salt: str) -> str:
    """The dev-split key: the dev set is the ``dev_size`` lowest keys, whatever the shard order."""
    return hashlib.sha256(f"{salt}\x00{example_id}".encode()).hexdigest()


def split_dev(rows: list[dict], dev_size: int, salt: str) -> tuple[list[dict], list[dict]]:
    ranked = sorted(rows, key=lambda r: dev_rank(r["example_id"], salt))
    return ranked[dev_size:], ranked[:dev_size]


def sample_dev(rows: list[dict], dev_size: int, seed: int) -> tuple[list[dict], list[dict]]:
    """main_sft.py's split: ``DataFrame.sample(frac=1, random_state=seed)`` shuffles the rows, the
    first ``dev_size`` are the dev set (in drawn order) and the rest train. The rows are drawn from
    in ``example_id`` order, so the draw does not depend on the shard layout."""
    ordered = sorted(rows, key=lambda r: r["example_id"])
    drawn = pd.RangeIndex(len(ordered)).to_series().sample(frac=1, random_state=seed)
    shuffled = [ordered[i] for i in drawn]
    return shuffled[dev_size:], shuffled[:dev_size]


def stable_subset(rows: list[dict], limit: int | None, salt: str) -> list[dict]:
    """``limit=``'s rows: the ``limit`` with the lowest dev-split keys (the same subset whatever the shard order)."""
    return sorted(rows, key=lambda r: dev_rank(r["example_id"], salt))[:limit] if limit else rows


def dev_split(rows: list[dict], data: TrainDataConfig, seed: int) -> tuple[list[dict], list[dict]]:
    """(train, dev) rows by ``data.dev_split``; the export job splits by this too, so both agree on every id
    (both functions read only ``example_id``)."""
    if data.dev_split == "sample":
        return sample_dev(rows, data.dev_size, seed)
    return split_dev(rows, data.dev_size, data.dev_salt)


def select_rows(rows: list[dict], keep: str, strategy: str | None, pairs: bool = False) -> tuple[list[dict], Counter]:
    """Rows usable for training under the rule, with a count of every reason a row was left out.

    ``pairs`` (method=dpo): only improved rows whose p0, the rejected plan, is there and differs
    from the final plan, the chosen one.
    """
    dropped: Counter = Counter()
    seen: set[str] = set()
    kept = []
    for row in rows:
        if row["example_id"] in seen:
            dropped["duplicate"] += 1
        elif row.get("error") is not None:
            dropped["error"] += 1
        elif strategy is not None and row.get("strategy") != strategy:
            dropped["other_strategy"] += 1
        elif not (row.get("final_plan") or "").strip():
            dropped["no_final_plan"] += 1
        elif (keep == "improved" or pairs) and not row.get("improved"):
            dropped["not_improved"] += 1
        elif pairs and not (row.get("p0") or "").strip():
            dropped["no_p0"] += 1
        elif pairs and row["p0"].strip() == row["final_plan"].strip():
            dropped["same_plans"] += 1
        elif not row.get("image_bytes") and not _image_location(row.get("image_path")):
            dropped["no_image"] += 1
        else:
            kept.append(row)
        seen.add(row["example_id"])
    return kept, dropped


def _image_location(path: str | None) -> str | None:
    # The distill job names in-memory images "bytes:<digest>"; such a row is trainable only with its bytes.
    return path if path and not path.startswith("bytes:") else None


def _resolve_image_path(path: str, image_root: str | None) -> str:
    """An object-store URI or an absolute path: Ray Train workers run in their own working directory."""
    if "://" in path:
        return path
    if image_root and not Path(path).is_absolute():
        if "://" in image_root:
            return f"{image_root.rstrip('/')}/{path}"
        path = str(Path(image_root) / path)
    return str(Path(path).absolute())


def to_example(row: dict, spec: PromptSpec, image_root: str | None, pairs: bool = False) -> dict[str, Any]:
    """A flat training example; with ``pairs`` also ``rejected``: p0 put as the completion is."""
    location = _image_location(row.get("image_path"))
    rejected = {"rejected": spec.completion(row["p0"])} if pairs else {}
    return {
        "example_id": row["example_id"],
        "image_path": _resolve_image_path(location, image_root) if location else None,
        "image_bytes": row.get("image_bytes") or None,
        "system": spec.system_prompt,
        "user": spec.user_text(row["request"]),
        "completion": spec.completion(row["final_plan"]),
        **rejected,
    }


@dataclass
class Splits:
    train: list[dict[str, Any]]
    dev: list[dict[str, Any]]
    shards: str  # the distill shard folder, or the export folder, read
    spec: PromptSpec
    counts: dict[str, int] = field(default_factory=dict)
    artifact: str | None = None  # the W&B dataset artifact read (None: the shard folder's own name)


def exported_splits(cfg: TrainConfig, origin: dict[str, Any]) -> Splits:
    """An export folder's splits as exported (:mod:`selfrevision.train.exported`), with its prompt's metadata."""
    train, dev = read_export(cfg.input, origin, cfg.method, cfg.data.dev_size, cfg.limit)
    n = len(train) + len(dev)
    return Splits(train, dev, str(Path(cfg.input).resolve()), PromptSpec(**origin["prompt"]),
                  {"rows": n, "usable": n, "train": len(train), "dev": len(dev)}, artifact=origin.get("wandb_artifact"))


def load_splits(cfg: TrainConfig) -> Splits:
    """Read the distill shards, keep rows by ``data.keep`` (method=dpo: the improved pairs) and split off
    the dev set; an export folder's splits are taken as exported."""
    origin = export_origin(cfg.input)
    if origin is not None:
        return exported_splits(cfg, origin)
    data = cfg.data
    spec = prompt_spec(data)
    shards = resolve_shards(cfg.input, data.source_model or cfg.model.name)
    # Only the columns examples need, never the large trace column; shards may lack some of them.
    schema = shard_schema(shards)
    present = set(schema.names) if schema is not None else set()
    table = read_shards(shards, columns=[c for c in SHARD_COLUMNS if c in present])
    missing = set(REQUIRED_COLUMNS) - set(table.column_names)
    if missing:
        raise ConfigError(f"input {shards!r}: shards lack the columns {sorted(missing)}; is this a distill run?")
    pairs = cfg.method == "dpo"
    if pairs and "p0" not in present:
        raise ConfigError(f"input {shards!r}: method=dpo needs the shards' p0 column (the rejected plans)")
    rows = table.to_pylist()
    del table
    kept, dropped = select_rows(rows, data.keep, data.strategy, pairs)
    kept = stable_subset(kept, cfg.limit, data.dev_salt)
    if len(kept) <= data.dev_size:
        rule = "improved pairs" if pairs else f"keep={data.keep}"
        raise ConfigError(f"input {shards!r}: {len(kept)} usable rows ({rule}; left out: "
                          f"{dict(dropped) or 'none'}) leave nothing to train on beside data.dev_size="
                          f"{data.dev_size}")
    train_rows, dev_rows = dev_split(kept, data, cfg.seed)
    counts = {"rows": len(rows), "usable": len(kept), "train": len(train_rows), "dev": len(dev_rows),
              **{f"dropped_{k}": v for k, v in sorted(dropped.items())}}
    return Splits(
        train=[to_example(r, spec, cfg.image_root, pairs) for r in train_rows],
        dev=[to_example(r, spec, cfg.image_root, pairs) for r in dev_rows],
        shards=shards, spec=spec, counts=counts,
    )


# --------------------------------------------------------------------------- examples -> batches

def cap_completion_tokens(batch: dict[str, Any], limit: int, pad_token_id: int) -> dict[str, Any]:
    """Cut each row after its first ``limit`` completion tokens and drop the all-padding tail.

    Rows are laid out ``[prompt, completion, padding]`` (TRL flushes them left), so everything
    after the ``limit``-th label is the rest of the completion or padding.
    """
    labels = batch["labels"]
    counted = labels != IGNORE_INDEX
    cut = (counted.cumsum(dim=1) > limit) & counted
    if not cut.any():
        return batch
    beyond = cut.cumsum(dim=1) > 0
    labels[beyond] = IGNORE_INDEX
    batch["attention_mask"][beyond] = 0
    batch["input_ids"][beyond] = pad_token_id
    width = int(batch["attention_mask"].sum(dim=1).max())
    for key in SEQUENCE_KEYS:
        if key in batch:
            batch[key] = batch[key][:, :width]
    return batch


def example_image(example: dict[str, Any], max_pixels: int, min_pixels: int):
    """Decoded and sized exactly as the distill job and the engines do, so training sees what inference sees."""
    image = load_image(example["image_bytes"] or example["image_path"], max_pixels=max_pixels)
    return fit_pixel_budget(image, max_pixels, min_pixels)


class PlanCollator:
    """Decode images, render prompt + completion with the chat template, mask the loss to the plan.

    ``target_format`` is ``data.target_format``: with ``main_sft`` each completion ends with " "
    and the tokenizer's EOS token inside the assistant turn and the conversation is tokenized at
    once (see the module docstring); ``max_length`` cuts whole examples (TRL's truncation).
    """

    def __init__(self, processor, max_completion_tokens: int | None, max_pixels: int, min_pixels: int = 1,
                 max_length: int | None = None, target_format: str = "plan"):
        from trl.trainer.sft_trainer import DataCollatorForVisionLanguageModeling

        self.processor = processor
        self.max_pixels = max_pixels
        self.min_pixels = min_pixels
        self.max_completion_tokens = max_completion_tokens
        self.pad_token_id = processor.tokenizer.pad_token_id
        self.joint = target_format == "main_sft"
        self.completion_suffix = f" {processor.tokenizer.eos_token}" if self.joint else ""
        self._collate = DataCollatorForVisionLanguageModeling(processor=processor, completion_only_loss=not self.joint,
                                                              max_length=max_length)

    def image(self, example: dict[str, Any]):
        return example_image(example, self.max_pixels, self.min_pixels)

    def __call__(self, examples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        features = []
        for example in examples:
            prompt, completion = chat_messages(example, self.completion_suffix)
            features.append({"images": [self.image(example)], "prompt": prompt, "completion": completion})
        batch = self._collate_joint(features) if self.joint else self._collate(features)
        if self.max_completion_tokens is None:
            return batch
        return cap_completion_tokens(batch, self.max_completion_tokens, self.pad_token_id)

    def _collate_joint(self, features: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        from trl.data_utils import prepare_multimodal_messages

        prompt_lengths = [
            self.processor.apply_chat_template(prepare_multimodal_messages(f["prompt"], f["images"]),
                                               add_generation_prompt=True, tokenize=True, return_dict=True,
                                               return_tensors="pt")["input_ids"].shape[-1]
            for f in features
        ]
        batch = self._collate([{"images": f["images"], "messages": f["prompt"] + f["completion"]} for f in features])
        for row, length in enumerate(prompt_lengths):  # rows are [conversation, padding]
            batch["labels"][row, :length] = IGNORE_INDEX
        return batch
