"""The export job: the train job's rows and split as a Hugging Face dataset, read back with ``datasets``.

Every export here is written by the job's real entry (``run_job`` with its schema and driver) and
read back with ``datasets.load_dataset``; the sft records go through TRL's own collator and the
tokens are compared with the train job's collator on the same run.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from datasets import load_dataset
from huggingface_hub import DatasetCard

from pipelines.export_job import run_export
from selfrevision.config import load_config
from selfrevision.config.loader import config_yaml
from selfrevision.distill.config import DistillConfig
from selfrevision.errors import ConfigError
from selfrevision.export.config import ExportConfig
from selfrevision.export.formats import verify_margin
from selfrevision.io import ShardWriter
from selfrevision.paths import REPO_ROOT
from selfrevision.prompts import parse_plan
from selfrevision.runtime import run_job
from selfrevision.train.data import load_splits
from tests.test_lineage import artifact_records, wandb_dirs  # noqa: F401 (wandb_dirs: W&B's folders in tmp_path)
from tests.test_train_data import distill_rows, train_config, write_distill_run

MODEL = "tiny-qwen2.5-vl"
COMMIT_URL = "https://huggingface.co/datasets/org/plans/commit/1"


def export(tmp_path: Path, run: Path, *args: str, name: str = "export") -> Path:
    """The job run in-process (W&B off unless ``args`` turn it on); the dataset folder it wrote."""
    code = run_job("export", ExportConfig, run_export, [f"input={run}", f"output_dir={tmp_path / 'runs'}",
                                                        f"run_name={name}", "wandb.mode=disabled", *args],
                   report=False)
    summary = json.loads((tmp_path / "runs" / name / "summary.json").read_text())
    assert code == 0, summary
    return Path(summary["output"])


def ids(dataset) -> set[str]:
    return set(dataset["example_id"])


def messy_run(root: Path) -> Path:
    """A run of two shards: the colours, then a duplicate of one, an error row and rows the rule drops."""
    run = write_distill_run(root)
    rows = distill_rows(root / "images")
    extra = [{**rows[0], "final_plan": "another plan"},  # a duplicate id: the first row wins
             {**rows[1], "example_id": "ex-error", "final_plan": None, "error": "engine_error: timeout"},
             {**rows[2], "example_id": "ex-bytes", "image_path": "bytes:abc"},
             *({**rows[i % 8], "example_id": f"ex-more-{i}"} for i in range(12))]
    ShardWriter(str(root / MODEL / "shards")).write(extra)
    return run


@pytest.mark.parametrize("args", [
    ["data.dev_size=3"],
    ["data.dev_size=4", "data.dev_split=sample", "seed=7"],
    ["data.dev_size=2", "data.keep=improved", "limit=9"],
])
def test_the_export_and_the_train_job_agree_on_every_id(tmp_path, args):
    run = messy_run(tmp_path / "run")
    splits = load_splits(train_config(f"input={run}", *args))
    data = load_dataset(str(export(tmp_path, run, *args, "rows_per_file=4")))
    assert ids(data["train"]) == {e["example_id"] for e in splits.train}
    assert ids(data["dev"]) == {e["example_id"] for e in splits.dev}
    # Each id's text is the train job's (of the first row with the id, where a run holds it twice).
    plans = {r["example_id"]: r["messages"][-1]["content"][0]["text"] for s in data.values() for r in s}
    assert plans == {e["example_id"]: e["completion"] for e in splits.train + splits.dev}
    summary = json.loads((tmp_path / "runs" / "export" / "summary.json").read_text())
    assert summary["data"] == splits.counts and summary["splits"] == {"train": len(splits.train),
                                                                      "dev": len(splits.dev)}


def test_parquet_files_in_the_hubs_layout_with_embedded_images(tmp_path, capsys):
    run = write_distill_run(tmp_path / "run")
    folder = export(tmp_path, run, "data.dev_size=2", "rows_per_file=4")
    assert sorted(p.name for p in (folder / "data").iterdir()) == [
        "dev-00000-of-00001.parquet", "train-00000-of-00002.parquet", "train-00001-of-00002.parquet"]
    # A second export into the same folder replaces the first.
    again = export(tmp_path, run, "data.dev_size=1", f"output={folder}", name="again")
    assert again == folder and len(load_dataset(str(folder))["dev"]) == 1
    for image_file in (tmp_path / "run" / "images").iterdir():
        image_file.unlink()  # the bytes are in the files, not a path to the run's images
    data = load_dataset(str(folder))
    record = data["train"][0]
    assert record["images"][0].size == (96, 72)
    assert data["train"].features["images"].feature.__class__.__name__ == "Image"
    assert [m["role"] for m in record["messages"]] == ["system", "user", "assistant"]
    assert record["messages"][1]["content"][0] == {"type": "image", "text": None}
    assert "image_root" in _fails(tmp_path, capsys, f"input={run}", "data.dev_size=1")


def test_sft_records_tokenize_as_the_train_job_trains(tmp_path, tiny_qwen_path):
    """TRL's own collator on the exported records builds the train job's tokens and images."""
    import torch
    from transformers import AutoProcessor
    from trl.trainer.sft_trainer import DataCollatorForVisionLanguageModeling

    from selfrevision.train.data import IGNORE_INDEX, PlanCollator

    run = write_distill_run(tmp_path / "run")
    args = ["data.dev_size=2", "data.prompt_format=planning_instruction"]
    splits = load_splits(train_config(f"input={run}", *args))
    exported = {r["example_id"]: r for r in load_dataset(str(export(tmp_path, run, *args)))["train"]}
    processor = AutoProcessor.from_pretrained(tiny_qwen_path)
    ours = PlanCollator(processor, None, max_pixels=96 * 72)(splits.train)
    trl = DataCollatorForVisionLanguageModeling(processor=processor)(
        [{"images": exported[e["example_id"]]["images"], "messages": exported[e["example_id"]]["messages"]}
         for e in splits.train])
    width = int(ours["attention_mask"].sum(dim=1).max())
    assert trl["input_ids"].shape[1] == width
    for key in ("input_ids", "attention_mask"):
        assert torch.equal(ours[key][:, :width], trl[key]), key
    assert torch.equal(ours["pixel_values"], trl["pixel_values"])
    assert torch.equal(ours["image_grid_thw"], trl["image_grid_thw"])
    # The train job's loss positions are the plan's: TRL's labels there, nothing else.
    trained = ours["labels"][:, :width] != IGNORE_INDEX
    assert torch.equal(ours["labels"][:, :width][trained], trl["labels"][trained]) and trained.any()


def test_preference_pairs_are_the_improved_examples_with_the_verify_margin(tmp_path):
    run = tmp_path / "run"
    rows = distill_rows(run / "images")
    final, p0 = rows[0]["final_plan"], rows[0]["p0"]
    trace = [{"index": 0, "stage": "initial_plan", "kind": "generate", "output": f"<plan>{p0}</plan>", "inputs": []},
             {"index": 1, "stage": "revise", "kind": "generate", "output": f"<plan>{final}</plan>", "inputs": [0]},
             {"index": 2, "stage": "verify", "kind": "score", "output": None, "inputs": [0, 1], "margin": 1.25},
             {"index": 3, "stage": "verify_swapped", "kind": "score", "output": None, "inputs": [1, 0],
              "margin": -0.5}]
    rows[0]["trace"] = json.dumps(trace)
    ShardWriter(str(run / MODEL / "shards")).write(rows)
    args = ["data.dev_size=1", "format=preference"]
    data = load_dataset(str(export(tmp_path, run, *args)))
    pairs = {r["example_id"]: r for s in data.values() for r in s}
    assert set(pairs) == {r["example_id"] for r in rows if r["improved"]}
    pair = pairs[rows[0]["example_id"]]
    assert pair["verify_margin"] == 1.25
    assert pair["chosen"] == [{"role": "assistant", "content": [{"type": "text", "text": final}]}]
    assert pair["rejected"] == [{"role": "assistant", "content": [{"type": "text", "text": p0}]}]
    assert [m["role"] for m in pair["prompt"]] == ["system", "user"] and len(pair["images"]) == 1
    assert all(pairs[i]["verify_margin"] is None for i in pairs if i != rows[0]["example_id"])
    # The pairs and their split are what the train job's DPO reads.
    dpo = load_splits(train_config(f"input={run}", "data.dev_size=1", "method=dpo"))
    assert ids(data["train"]) == {e["example_id"] for e in dpo.train} and ids(data["dev"]) == {
        e["example_id"] for e in dpo.dev}


def test_the_margin_is_the_verify_of_p0_against_the_final_plan():
    steps = [{"index": 0, "kind": "generate", "output": "1. a"}, {"index": 1, "kind": "generate", "output": "1. b"},
             {"index": 2, "kind": "score", "inputs": [0, 1], "margin": -2.0},
             {"index": 3, "kind": "generate", "output": "1. c"},
             {"index": 4, "kind": "score", "inputs": [1, 3], "margin": 3.0},  # not against p0
             {"index": 5, "kind": "score", "inputs": [0, 3], "margin": 0.5}]
    assert verify_margin(json.dumps(steps), "1. a", "1. c", parse_plan) == 0.5
    assert verify_margin(json.dumps(steps), "1. a", "1. b", parse_plan) == -2.0
    assert verify_margin(json.dumps(steps), "1. a", "1. z", parse_plan) is None
    assert verify_margin(None, "1. a", "1. c", parse_plan) is None


def test_full_keeps_every_shard_column(tmp_path):
    run = tmp_path / "run"
    rows = [{**r, "trace": json.dumps([{"index": 0, "stage": "initial_plan"}]), "n_calls": 1}
            for r in distill_rows(run / "images")]
    ShardWriter(str(run / MODEL / "shards")).write(rows)
    data = load_dataset(str(export(tmp_path, run, "data.dev_size=2", "format=full")))
    columns = set(rows[0]) - {"image_bytes"} | {"images"}
    assert set(data["train"].column_names) == columns
    record = data["dev"][0]
    assert json.loads(record["trace"]) == [{"index": 0, "stage": "initial_plan"}] and record["n_calls"] == 1


def test_the_card_says_what_made_the_data(tmp_path):
    run = tmp_path / "run"
    figures = {"rounds": 1, "n_calls": 4, "prompt_tokens": 100, "completion_tokens": 20, "wall_time_s": 1.0,
               "engine_time_s": 0.5, "flags": "{}"}
    rows = [{**r, **figures} for r in distill_rows(run / "images")]
    rows.append({**rows[0], "example_id": "ex-error", "final_plan": None, "error": "engine_error: timeout"})
    ShardWriter(str(run / MODEL / "shards")).write(rows)
    distill = load_config(DistillConfig, REPO_ROOT / "conf" / "distill.yaml", ["loop.strategy=crv_reference"])
    (run / "config.yaml").write_text(config_yaml(distill))
    (run / MODEL / "summary.json").write_text(json.dumps(
        {"model": MODEL, "path": "tiny:qwen2_5_vl", "engine": "transformers", "strategy": "crv_reference"}))
    folder = export(tmp_path, run, "data.dev_size=2", "license=cc-by-4.0")
    card = DatasetCard.load(folder / "README.md")
    meta = card.data.to_dict()
    assert meta["license"] == "cc-by-4.0" and meta["task_categories"] == ["image-text-to-text"]
    assert meta["size_categories"] == ["n<1K"]
    system = load_splits(train_config(f"input={run}", "data.dev_size=2")).spec.system_prompt
    assert meta["selfrevision"] == {"format": "sft", "model": MODEL, "source": str(run / MODEL / "shards"),
                                    "wandb_artifact": "export-export", "prompt": {
                                        "prompt_format": "bare_request", "prompt_id": None, "wrap_plan_tags": False,
                                        "system_prompt": system}}
    assert meta["configs"] == [{"config_name": "default", "data_files": [
        {"split": "train", "path": "data/train-*"}, {"split": "dev", "path": "data/dev-*"}]}]
    info = meta["dataset_info"]
    assert [f["name"] for f in info["features"]] == ["example_id", "images", "messages"]
    assert {s["name"]: s["num_examples"] for s in info["splits"]} == {"train": 6, "dev": 2}
    text = card.text
    for expected in ("strategy `crv_reference`", "`tiny:qwen2_5_vl`", "engine `transformers`", "critique@paper-v1",
                     "verify@paper-v1", "git_commit:", "selfrevision: 0.1.0", "Calls per example: 4.00",
                     "Examples: 9 (8 ok, 1 errors)", "Improved over p0: 4 (50.0%",
                     "Errors by reason: {'engine_error': 1}", "Tokens: 900 prompt"):
        assert expected.lower() in text.lower(), expected
    software = yaml.safe_load(text.split("## Software", 1)[1].split("```yaml", 1)[1].split("```", 1)[0])
    assert software["export_config"]["format"] == "sft" and software["git_commit"]
    assert "loop:\n  strategy: crv_reference" in text  # the run's resolved config, as written


@pytest.mark.parametrize("method, fmt", [("sft", "sft"), ("dpo", "preference")])
def test_the_train_job_trains_on_an_export_as_on_its_run(tmp_path, method, fmt):
    """An export folder as the train job's input gives the examples, splits and prompt the run gives."""
    from selfrevision.train.data import example_image

    run = messy_run(tmp_path / "run")
    args = ["data.dev_size=2", "data.prompt_format=planning_instruction", f"method={method}"]
    direct = load_splits(train_config(f"input={run}", *args))
    folder = export(tmp_path, run, *args[:2], f"format={fmt}")
    exported = load_splits(train_config(f"input={folder}", f"method={method}", "data.dev_size=1"))
    assert exported.spec.metadata() == direct.spec.metadata() and exported.shards == str(folder)
    assert exported.counts == {"rows": len(direct.train) + 2, "usable": len(direct.train) + 2,
                               "train": len(direct.train), "dev": 2}
    texts = ("example_id", "system", "user", "completion", *(["rejected"] if method == "dpo" else []))
    for ours, theirs in ((exported.train, direct.train), (exported.dev, direct.dev)):
        assert sorted([e[k] for k in texts] for e in ours) == sorted([e[k] for k in texts] for e in theirs)
    by_id = {e["example_id"]: e for e in direct.train}
    for example in exported.train:
        assert example["image_path"] is None and example["image_bytes"]
        assert example_image(example, 96 * 72, 1).tobytes() == (
            example_image(by_id[example["example_id"]], 96 * 72, 1).tobytes())
    other = "dpo" if method == "sft" else "sft"
    with pytest.raises(ConfigError, match=f"a {fmt} export; method={other} trains on"):
        load_splits(train_config(f"input={folder}", f"method={other}"))
    with pytest.raises(ConfigError, match="limit=3: input .* is an export, trained on as exported"):
        load_splits(train_config(f"input={folder}", f"method={method}", "limit=3"))


def test_the_export_is_the_dataset_artifact_train_uses(tmp_path):
    from selfrevision.config.schema import WandbConfig
    from selfrevision.tracking import Tracker

    folder = export(tmp_path, write_distill_run(tmp_path / "run"), "data.dev_size=2", "wandb.mode=offline",
                    name="shared")
    splits = load_splits(train_config(f"input={folder}", "data.dev_size=1"))
    train = Tracker(WandbConfig(mode="offline"), tmp_path / "train", "t", {}, job_type="train")
    train.use_dataset(splits.shards, splits.artifact)
    train.finish()
    [logged] = artifact_records(tmp_path / "runs" / "shared")
    [used] = artifact_records(tmp_path / "train")
    assert logged["name"] == used["name"] == splits.artifact == "export-shared"
    assert (logged["type"], logged["used"], used["used"]) == ("dataset", False, True)
    assert logged["digest"] == used["digest"]


def test_push_to_hub_is_the_librarys_upload_of_the_folder(tmp_path, monkeypatch):
    """No Hub stand-in runs here: HfApi is replaced and the calls it was given are checked."""
    import huggingface_hub

    calls = []

    class RecordingApi:
        def create_repo(self, *args, **kwargs):
            calls.append(("create_repo", args, kwargs))

        def upload_folder(self, **kwargs):
            calls.append(("upload_folder", (), kwargs))
            return huggingface_hub.CommitInfo(commit_url=COMMIT_URL, commit_message="", commit_description="", oid="1")

    monkeypatch.setattr(huggingface_hub, "HfApi", RecordingApi)
    monkeypatch.setenv("HF_TOKEN", "hf_test")
    run = write_distill_run(tmp_path / "run")
    folder = export(tmp_path, run, "data.dev_size=2", "push_to_hub=org/plans", "private=false")
    assert calls == [
        ("create_repo", ("org/plans",), {"repo_type": "dataset", "private": False, "exist_ok": True}),
        ("upload_folder", (), {"repo_id": "org/plans", "repo_type": "dataset", "folder_path": str(folder),
                               "commit_message": f"SelfReVision export (sft) of {run}"})]
    summary = json.loads((tmp_path / "runs" / "export" / "summary.json").read_text())
    assert summary["pushed"] == COMMIT_URL


def _fails(tmp_path, capsys, *args: str) -> str:
    code = run_job("export", ExportConfig, run_export, [f"output_dir={tmp_path / 'runs'}", *args], report=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("export: "), err
    return err[0]


def test_one_line_errors_before_anything_is_written(tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.delenv("HUGGING_FACE_HUB_TOKEN", raising=False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_TOKEN_PATH", str(tmp_path / "no-token"))
    run = write_distill_run(tmp_path / "run")
    line = _fails(tmp_path, capsys, f"input={run}", "push_to_hub=org/plans", "run_name=push")
    assert "push_to_hub: pushing to org/plans needs a Hugging Face token" in line
    assert not (tmp_path / "runs" / "push" / "dataset").exists()
    assert "format" in _fails(tmp_path, capsys, f"input={run}", "format=dpo")
    assert "data.dev_size=9" in _fails(tmp_path, capsys, f"input={run}", "data.dev_size=9")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert "holds other files" in _fails(tmp_path, capsys, f"input={run}", f"output={tmp_path / 'other'}")
    two = tmp_path / "two"
    write_distill_run(two, "model-a"), write_distill_run(two, "model-b")
    assert "2 model folders with shards (model-a, model-b); set data.source_model" in _fails(
        tmp_path, capsys, f"input={two}")
