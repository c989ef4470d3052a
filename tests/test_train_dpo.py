"""method=dpo: preference pairs from a distill run (the final plan chosen over p0), asked as SFT asks,
batched by TRL's own vision preference collator; then the train job with 2 Ray Train workers (full
fine-tuning under ZeRO-2 with TRL's reference copy; LoRA under ZeRO-3 with the adapters switched off
as the reference), one reading the distill run, one its export as a preference set; each checkpoint
loads as an evaluate source, and the W&B runs record the lineage (export -> checkpoint)."""

from __future__ import annotations

import pytest
from test_lineage import artifact_records
from test_train_data import distill_rows, train_config, write_distill_run
from test_train_lora import evaluate_plans
from test_train_ray import assert_loads_and_generates, job_args, summary_of
from transformers import AutoProcessor

from pipelines.export_job import run_export
from pipelines.train_job import run_train
from selfrevision.export.config import ExportConfig
from selfrevision.runtime import run_job
from selfrevision.tracking import export_artifact_name, model_artifact_name
from selfrevision.train.config import TrainConfig
from selfrevision.train.data import PlanCollator, load_splits, select_rows
from selfrevision.train.preference import PreferenceCollator

DPO = ["method=dpo", "dpo.beta=0.5", "optim.max_steps=6", "optim.eval_steps=3", "data.dev_size=1"]


def test_pairs_are_the_improved_rows_final_plan_over_p0(tmp_path):
    rows = distill_rows(tmp_path)
    same = {**rows[0], "example_id": "ex-same", "p0": rows[0]["final_plan"]}
    no_p0 = {**rows[2], "example_id": "ex-no-p0", "p0": None}
    kept, dropped = select_rows([*rows, same, no_p0], "finished", None, pairs=True)
    assert {r["example_id"] for r in kept} == {r["example_id"] for r in rows if r["improved"]}
    assert dropped == {"not_improved": 4, "same_plans": 1, "no_p0": 1}

    splits = load_splits(train_config(f"input={write_distill_run(tmp_path / 'distill')}", "method=dpo",
                                      "data.dev_size=1"))
    assert (len(splits.train), len(splits.dev), splits.counts["dropped_not_improved"]) == (3, 1, 4)
    by_id = {r["example_id"]: r for r in rows}
    for example in splits.train + splits.dev:
        assert example["completion"] == by_id[example["example_id"]]["final_plan"]
        assert example["rejected"] == by_id[example["example_id"]]["p0"]


def test_the_pairs_prompt_is_the_sft_prompt_and_only_completions_count(tmp_path, tiny_qwen_path):
    processor = AutoProcessor.from_pretrained(tiny_qwen_path)
    splits = load_splits(train_config(f"input={write_distill_run(tmp_path)}", "method=dpo", "data.dev_size=0"))
    examples = splits.train[:2]
    batch = PreferenceCollator(processor, max_pixels=96 * 72)(examples)
    sft = PlanCollator(processor, None, max_pixels=96 * 72)(examples)
    assert batch["input_ids"].shape[0] == 4  # chosen rows, then rejected rows
    tokenizer = processor.tokenizer
    for row, example in enumerate(examples):
        prompt_length = int((sft["labels"][row] == -100).logical_and(sft["attention_mask"][row] == 1).sum())
        for offset, text in ((0, example["completion"]), (2, example["rejected"])):
            ids, mask = batch["input_ids"][row + offset], batch["completion_mask"][row + offset]
            assert ids[:prompt_length].tolist() == sft["input_ids"][row][:prompt_length].tolist()
            assert not mask[:prompt_length].any()
            assert tokenizer.decode(ids[mask.bool()]).startswith(text)


def test_dpo_refuses_the_sft_only_recipe_switches():
    with pytest.raises(ValueError, match="optim.loss_scaling"):
        train_config("method=dpo", "optim.loss_scaling=accumulation_steps")
    with pytest.raises(ValueError, match="data.target_format"):
        train_config("method=dpo", "data.target_format=main_sft")


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_zero2_dpo_on_an_exported_preference_set_records_its_lineage(ray_local, tmp_path, tiny_qwen_path):
    """The distill run exported as a preference set (jobs/export.py), then trained on as exported."""
    args = job_args(tmp_path, tiny_qwen_path, "dpo", *DPO, "wandb.mode=offline")
    exported = run_job("export", ExportConfig, run_export, [
        f"input={tmp_path / 'distill'}", "format=preference", "data.dev_size=1", f"output_dir={tmp_path / 'runs'}",
        "run_name=pairs", "wandb.mode=offline"], report=False)
    assert exported == 0
    folder = summary_of(tmp_path, "pairs")["output"]
    assert run_job("train", TrainConfig, run_train, argv=[*args, f"input={folder}"]) == 0
    summary = summary_of(tmp_path, "dpo")
    assert summary["method"] == "dpo" and summary["steps"] == 6 and summary["data"]["train"] == 3
    assert summary["data"]["shards"] == folder
    assert summary["last_loss"] < summary["first_loss"], summary  # from log 2 (policy = reference) down
    assert_loads_and_generates(summary)
    evaluate_plans(summary["best_checkpoint"], tmp_path / "distill", tmp_path / "cache")

    # The export logged its folder; the worker used it and the driver logged the checkpoint, on one W&B run.
    [written] = artifact_records(tmp_path / "runs" / "pairs")
    used, logged = artifact_records(tmp_path / "runs" / "dpo")
    assert (used["name"], used["type"], used["used"]) == (export_artifact_name("pairs"), "dataset", True)
    assert (written["name"], written["used"], written["digest"]) == (used["name"], False, used["digest"])
    assert (logged["name"], logged["type"], logged["used"]) == (model_artifact_name("dpo"), "model", False)
    assert used["run"] == logged["run"]


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_zero3_dpo_with_lora_uses_the_base_model_as_reference(ray_local, tmp_path, tiny_qwen_path):
    args = job_args(tmp_path, tiny_qwen_path, "dpo-lora", *DPO, "optim.deepspeed=zero3", "lora.enabled=true",
                    "lora.dropout=0")
    assert run_job("train", TrainConfig, run_train, argv=args) == 0
    summary = summary_of(tmp_path, "dpo-lora")
    assert summary["lora"] and summary["last_loss"] < summary["first_loss"], summary
    assert_loads_and_generates(summary)
