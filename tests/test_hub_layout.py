"""Checkpoints in the published weight layout: the header-only rename keeps every tensor, transformers
loads the renamed folder to the same weights, and an export renames as it copies (vLLM's loading of
such a folder is tested in tests/vllm, Gemma 3 among the families)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from transformers import AutoModelForImageTextToText

from selfrevision.models.hub_layout import copy_safetensors, rename_index, renamer, to_hub_layout


def names(path: Path) -> set[str]:
    with safe_open(str(path), "pt") as handle:
        return set(handle.keys())


def test_tiny_gemma_is_built_with_the_published_vision_tower_names(tiny_gemma_path, tiny_qwen_path):
    gemma = names(Path(tiny_gemma_path) / "model.safetensors")
    vision = {n for n in gemma if n.startswith("vision_tower.")}
    assert vision and all(n.startswith("vision_tower.vision_model.") for n in vision)
    assert not to_hub_layout(tiny_qwen_path)  # Qwen's layout is already the published one


def test_rename_rewrites_only_names_and_transformers_loads_the_same_weights(tiny_gemma_path, tmp_path):
    # The layout transformers 5 writes: the vision tower without its vision_model level.
    written = tmp_path / "written"
    shutil.copytree(tiny_gemma_path, written)
    tensors = load_file(str(written / "model.safetensors"))
    flat = {n.replace("vision_tower.vision_model.", "vision_tower."): t for n, t in tensors.items()}
    save_file(flat, str(written / "model.safetensors"), metadata={"format": "pt"})

    published = tmp_path / "published"
    shutil.copytree(written, published)
    assert to_hub_layout(published) and to_hub_layout(published)  # idempotent
    renamed = load_file(str(published / "model.safetensors"))
    assert renamed.keys() == tensors.keys()
    assert all(torch.equal(renamed[n], tensors[n]) for n in tensors)
    with safe_open(str(published / "model.safetensors"), "pt") as handle:
        assert handle.metadata() == {"format": "pt"}
    assert (8 + int.from_bytes((published / "model.safetensors").read_bytes()[:8], "little")) % 8 == 0

    before = AutoModelForImageTextToText.from_pretrained(written).state_dict()
    model, info = AutoModelForImageTextToText.from_pretrained(published, output_loading_info=True)
    assert not info["missing_keys"] and not info["unexpected_keys"]
    assert all(torch.equal(before[n], t) for n, t in model.state_dict().items())


def test_sharded_index_and_stream_copy_use_the_same_names(tmp_path):
    rename = renamer({"model_type": "gemma3"})
    index = {"metadata": {"total_size": 8}, "weight_map": {"vision_tower.encoder.w": "a.safetensors",
                                                           "language_model.model.w": "b.safetensors"}}
    out = json.loads(rename_index(json.dumps(index), rename))
    assert out["weight_map"] == {"vision_tower.vision_model.encoder.w": "a.safetensors",
                                 "language_model.model.w": "b.safetensors"}
    assert out["metadata"] == index["metadata"]
    save_file({"vision_tower.encoder.w": torch.arange(3.0)}, str(tmp_path / "a.safetensors"))
    with (tmp_path / "a.safetensors").open("rb") as src, (tmp_path / "b.safetensors").open("wb") as dst:
        copy_safetensors(src, dst, rename)
    assert torch.equal(load_file(str(tmp_path / "b.safetensors"))["vision_tower.vision_model.encoder.w"],
                       torch.arange(3.0))
    assert renamer({"model_type": "qwen2_5_vl"}) is None


@pytest.mark.timeout(120)
def test_export_writes_the_published_layout(tiny_gemma_path, tmp_path):
    from ray.train import Checkpoint

    from selfrevision.train.checkpoint import HF_SUBDIR, export_hf_checkpoint
    from selfrevision.train.records import METADATA_FILE

    # A Ray Train checkpoint whose weights transformers 5 wrote (flat vision tower) and resume state.
    folder = tmp_path / "ckpt" / HF_SUBDIR
    shutil.copytree(tiny_gemma_path, folder)
    tensors = load_file(str(folder / "model.safetensors"))
    save_file({n.replace("vision_tower.vision_model.", "vision_tower."): t for n, t in tensors.items()},
              str(folder / "model.safetensors"), metadata={"format": "pt"})
    (folder / METADATA_FILE).write_text("{}")
    (folder / "optimizer.pt").write_bytes(b"state")
    dest = export_hf_checkpoint(Checkpoint.from_directory(str(tmp_path / "ckpt")), str(tmp_path / "export"))
    assert not (Path(dest) / "optimizer.pt").exists()
    exported = load_file(str(Path(dest) / "model.safetensors"))
    assert exported.keys() == tensors.keys() and all(torch.equal(exported[n], tensors[n]) for n in tensors)
