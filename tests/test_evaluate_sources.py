"""Evaluation sets and plan sources: content-derived example keys, the published CSVs, unreadable
images, distill strategies and the prompt format a checkpoint records."""

from __future__ import annotations

import json
import shutil

import pytest
from PIL import Image

from selfrevision.config import ModelConfig
from selfrevision.engines import asker
from selfrevision.errors import ConfigError
from selfrevision.evaluate.cache import RecordCache
from selfrevision.evaluate.config import CheckpointSource, DatasetConfig, DistillSource
from selfrevision.evaluate.sources import ImageStore, distill_plans, generated_plans, load_evalset
from selfrevision.io import ShardWriter
from tests.fakes.scripted_engine import ScriptedEngine


def shard_rows(images, strategy="crv"):
    return [
        {
            "example_id": f"x{i}",
            "image_path": str(p),
            "request": f"Tidy up {i}",
            "strategy": strategy,
            "p0": "1. Look",
            "final_plan": f"1. Look\n2. Tidy {i}",
            "n_calls": 5,
            "error": None,
        }
        for i, p in enumerate(images)
    ]


@pytest.fixture
def scenes(tmp_path):
    paths = []
    for i in range(3):
        path = tmp_path / "img" / f"s{i}.png"
        path.parent.mkdir(exist_ok=True)
        Image.new("RGB", (16, 16), (80 * i, 0, 0)).save(path)
        paths.append(path)
    return paths


def test_the_published_block_csv_reads_with_image_root_and_keys_follow_content(tmp_path, reference_data):
    reference = str(reference_data)
    cfg = DatasetConfig(name="blocks", input=f"{reference}/block_eval.csv", image_root=reference, limit=20)
    evalset = load_evalset(cfg, ImageStore())
    assert len(evalset.examples) == 20
    first = next(iter(evalset.examples.values()))
    assert first.image_path == f"{reference}/block_images/place-blocks_0.png"
    assert first.request == "Form a shape of an uppercase X with the blocks."
    # the same image under another name and folder is the same example
    copy = tmp_path / "elsewhere" / "renamed.png"
    copy.parent.mkdir()
    shutil.copy(first.image_path, copy)
    csv = tmp_path / "copy.csv"
    csv.write_text(f"User_Input,Image_Path\n{first.request},{copy}\n")
    [again] = load_evalset(DatasetConfig(name="copy", input=str(csv)), ImageStore()).examples
    assert again == first.key


def test_unreadable_images_are_skipped_and_counted(tmp_path, scenes):
    broken = tmp_path / "img" / "broken.png"
    broken.write_bytes(b"not a png")
    csv = tmp_path / "pairs.csv"
    csv.write_text(f"User_Input,Image_Path\nok,{scenes[0]}\nbad,{broken}\nlost,{tmp_path / 'gone.png'}\n")
    evalset = load_evalset(DatasetConfig(name="p", input=str(csv)), ImageStore())
    assert [e.request for e in evalset.examples.values()] == ["ok"]
    assert dict(evalset.skipped) == {"image_corrupt": 1, "image_missing": 1}


def test_the_published_hamster_csv_needs_image_root(reference_data):
    with pytest.raises(ConfigError, match="YOUR_PATH"):
        load_evalset(DatasetConfig(name="h", input=f"{reference_data}/hamster_eval.csv"), ImageStore())


def test_distill_strategies_must_be_named_when_a_model_ran_several(tmp_path, scenes):
    run = tmp_path / "run"
    ShardWriter(str(run / "m" / "shards")).write(
        shard_rows(scenes, "crv")
        + [
            {**row, "example_id": f"b{i}", "strategy": "best_of_n", "final_plan": "1. Best"}
            for i, row in enumerate(shard_rows(scenes))
        ]
    )
    evalset = load_evalset(DatasetConfig(name="d", input=str(run)), ImageStore())
    assert len(evalset.examples) == 3  # both strategies ran on the same three examples
    with pytest.raises(ConfigError, match="m:final_plan@<strategy>"):
        distill_plans(DistillSource(model="m"), evalset)
    best = distill_plans(DistillSource(model="m", strategy="best_of_n"), evalset)
    assert best.label == "Best-of-N" and set(best.plans.values()) == {"1. Best"}
    assert set(best.extra_calls.values()) == {4.0}
    p0 = distill_plans(DistillSource(model="m", plan="p0", strategy="crv"), evalset)
    assert p0.label == "p0" and set(p0.extra_calls.values()) == {0.0}
    assert distill_plans(DistillSource(model="other"), evalset) is None


@pytest.mark.parametrize(
    ("meta", "expected_text"),
    [
        ({"prompt_format": "bare_request", "system_prompt": ""}, "Tidy up 0"),
        (
            {
                "prompt_format": "planning_instruction",
                "system_prompt": "Be a robot.",
                "prompt_id": "fewshot_plan@paper-v1",
            },
            "You are writing instructions for a robot in the image. Make a detailed plan which responds "
            "to the users input.\nYou can only use",
        ),
    ],
)
def test_checkpoint_plans_follow_the_prompt_format_it_was_trained_with(
    tmp_path, scenes, monkeypatch, meta, expected_text
):
    run = tmp_path / "run"
    ShardWriter(str(run / "m" / "shards")).write(shard_rows(scenes[:1]))
    evalset = load_evalset(DatasetConfig(name="d", input=str(run)), ImageStore())
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    (checkpoint / "selfrevision.json").write_text(json.dumps(meta))
    engine = ScriptedEngine(lambda call: "1. Walk over\n2. Tidy the desk")
    monkeypatch.setattr(asker, "build_engine", lambda model: engine)
    source = CheckpointSource(model=ModelConfig(path=str(checkpoint)))
    plans = generated_plans(source, "sft", evalset, RecordCache(str(tmp_path / "cache")))
    [call] = engine.calls
    assert call.prompt.startswith(expected_text) and call.sampling.greedy and len(call.image_keys) == 1
    roles = [m["role"] for m in call.messages]
    assert roles == (["system", "user"] if meta["system_prompt"] else ["user"])
    assert list(plans.plans.values()) == ["1. Walk over\n2. Tidy the desk"]
    # cached: asking again costs nothing; a retrained checkpoint (new metadata) asks again
    generated_plans(source, "sft", evalset, RecordCache(str(tmp_path / "cache")))
    assert len(engine.calls) == 1
    (checkpoint / "selfrevision.json").write_text(json.dumps({**meta, "global_step": 200}))
    generated_plans(source, "sft", evalset, RecordCache(str(tmp_path / "cache")))
    assert len(engine.calls) == 2


def test_a_checkpoint_without_its_prompt_metadata_is_a_config_error(tmp_path, scenes):
    run = tmp_path / "run"
    ShardWriter(str(run / "m" / "shards")).write(shard_rows(scenes[:1]))
    evalset = load_evalset(DatasetConfig(name="d", input=str(run)), ImageStore())
    source = CheckpointSource(model=ModelConfig(path=str(tmp_path / "no-meta")))
    with pytest.raises(ConfigError, match="selfrevision.json"):
        generated_plans(source, "sft", evalset, RecordCache(None))


def test_extra_calls_are_the_calls_beyond_the_base_plan_read_from_the_trace(tmp_path, scenes):
    """+#Inf: best-of-N's 5 samples + 1 selection are all extra (6), a p0 and its retries are not."""
    def trace(*stages):
        return json.dumps([{"index": i, "stage": s} for i, s in enumerate(stages)])

    run = tmp_path / "run"
    bon = trace(*["sample"] * 5, "select_best")
    crv = trace(*["initial_plan"] * 2, "critique", "revise", "critique", "revise", "verify", "verify_p0")
    ShardWriter(str(run / "m" / "shards")).write(
        [{**row, "strategy": "best_of_n", "n_calls": 6, "trace": bon} for row in shard_rows(scenes)]
        + [{**row, "example_id": f"c{i}", "strategy": "crv_reference", "n_calls": 8, "trace": crv}
           for i, row in enumerate(shard_rows(scenes))]
    )
    evalset = load_evalset(DatasetConfig(name="d", input=str(run)), ImageStore())
    best = distill_plans(DistillSource(model="m", strategy="best_of_n"), evalset)
    assert set(best.extra_calls.values()) == {6.0}
    reference = distill_plans(DistillSource(model="m", strategy="crv_reference"), evalset)
    assert set(reference.extra_calls.values()) == {6.0}
