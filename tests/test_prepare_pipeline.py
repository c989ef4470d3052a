"""The prepare job end to end on local Ray: a fake Places365 tree full of problem files, the openai
engine against a fake HTTP server answering in the paper's formats, resume, parquet bytes, and the
tiny local model through the filter stage."""

from __future__ import annotations

import io
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pipelines.prepare_job import run_prepare
from selfrevision.data.inputs import read_pairs
from selfrevision.data.pairs import PAIR_COLUMNS
from selfrevision.io import list_shards, read_shards
from selfrevision.prepare.config import PrepareConfig
from selfrevision.runtime import run_job
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest
from tests.fixtures import prepare_data as data
from tests.fixtures.prepare_replies import PaperFormatServer

BUDGET = 448 * 896


def scene(width: int, seed: int, mode: str = "RGB") -> Image.Image:
    return data.scene(width, 240, seed).convert(mode)


# file name -> (category, bytes). Widths are unique so the fake server can tell the images apart.
FILES = {
    "keep.jpg": ("kitchen", data.encode(scene(330, 1))),
    "fenced.jpg": ("kitchen", data.encode(scene(331, 2))),
    "blurred.jpg": ("kitchen", data.encode(data.blurred(scene(345, 3)))),
    "dark.jpg": ("kitchen", data.encode(data.dark(scene(346, 4)))),
    "corrupt.jpg": ("kitchen", data.corrupt_bytes()),
    "truncated.jpg": ("kitchen", data.truncated_jpeg(scene(347, 5))),
    "empty.jpg": ("kitchen", b""),
    "grey.jpg": ("bazaar/indoor", data.encode(scene(332, 6, "L"))),
    "cmyk.jpg": ("bazaar/indoor", data.encode(scene(333, 7, "CMYK"))),
    "rotated.jpg": ("bazaar/indoor", data.exif_rotated_jpeg(scene(334, 8))),
    "huge.jpg": ("bazaar/indoor", data.huge_jpeg()),
    "zoomed.jpg": ("bazaar/indoor", data.encode(scene(335, 9))),
    "filtered.jpg": ("bazaar/indoor", data.encode(scene(336, 10))),
    "invalid.jpg": ("pub/indoor", data.encode(scene(337, 11))),
    "missing_key.jpg": ("pub/indoor", data.encode(scene(338, 12))),
    "no_blurry_key.jpg": ("pub/indoor", data.encode(scene(339, 13))),
    "retried.jpg": ("pub/indoor", data.encode(scene(340, 14))),
    "bad_goals.jpg": ("pub/indoor", data.encode(scene(341, 15))),
    "rgba.png": ("barn", data.rgba_png(scene(342, 16))),
    "palette.png": ("barn", data.palette_png(scene(343, 17))),
    "sixteen.png": ("barn", data.sixteen_bit_png(344, 240, seed=18)),
    "small.jpg": ("barn", data.encode(data.scene(100, 80, 19))),
    "bomb.png": ("barn", data.bomb_png()),
    "not_a_paper_category.jpg": ("airfield", data.encode(scene(348, 20))),
}
# file name -> (status, stage, reasons)
EXPECTED = {
    "keep.jpg": ("kept", "goals", []),
    "fenced.jpg": ("kept", "goals", []),
    "blurred.jpg": ("filtered", "checks", ["blurry"]),
    "dark.jpg": ("filtered", "checks", ["dark", "blurry"]),
    "corrupt.jpg": ("error", "checks", ["corrupt"]),
    "truncated.jpg": ("error", "checks", ["corrupt"]),
    "empty.jpg": ("error", "checks", ["empty_file"]),
    "grey.jpg": ("kept", "goals", []),
    "cmyk.jpg": ("kept", "goals", []),
    "rotated.jpg": ("kept", "goals", []),
    "huge.jpg": ("kept", "goals", []),
    "zoomed.jpg": ("filtered", "filter", ["zoomed-in=somewhat zoomed-in"]),
    "filtered.jpg": ("filtered", "filter", ["decision=filter"]),
    "invalid.jpg": ("error", "filter", ["filter_invalid_reply"]),
    "missing_key.jpg": ("error", "filter", ["filter_invalid_reply"]),
    "no_blurry_key.jpg": ("kept", "goals", []),
    "retried.jpg": ("kept", "goals", []),
    "bad_goals.jpg": ("error", "goals", ["goals_invalid_reply"]),
    "rgba.png": ("kept", "goals", []),
    "palette.png": ("kept", "goals", []),
    "sixteen.png": ("kept", "goals", []),
    "small.jpg": ("filtered", "checks", ["too_small"]),
    "bomb.png": ("error", "checks", ["too_large"]),
}


@pytest.fixture(scope="module")
def places(tmp_path_factory) -> Path:
    images: dict[str, dict[str, bytes]] = {}
    for name, (category, raw) in FILES.items():
        images.setdefault(category, {})[name] = raw
    return data.places365_tree(tmp_path_factory.mktemp("places365"), images)


def run(run_dir: Path, *overrides: str) -> dict:
    args = [
        f"output_dir={run_dir.parent}",
        f"run_name={run_dir.name}",
        "wandb.mode=disabled",
        "progress=false",
        *overrides,
    ]
    assert run_job("prepare", PrepareConfig, run_prepare, args) == 0
    return json.loads((run_dir / "summary.json").read_text())


def by_name(table: pa.Table) -> dict[str, dict]:
    return {Path(r["image_path"]).name: r for r in table.to_pylist()}


def requests_of(server: FakeOpenAIServer, stage: str) -> list[RecordedRequest]:
    marker = "You are evaluating an image"
    return [r for r in server.requests if (marker in " ".join(r.texts())) == (stage == "filter")]


@pytest.mark.timeout(240)
def test_every_image_is_accounted_for_and_resumes_exactly_once(ray_local, places, tmp_path):
    responder = PaperFormatServer()
    with FakeOpenAIServer(responder=responder) as server:
        api = [
            f"models.0.openai.base_url={server.base_url}",
            "filter.retries=1",
            "goals.retries=1",
            "output.shard_rows=5",
        ]
        run_dir = tmp_path / "run"
        summary = run(run_dir, f"input={places}", *api)

        decisions = by_name(read_shards(str(run_dir / "decisions")))
        assert set(decisions) == set(EXPECTED)  # every selected image once; airfield is not a paper category
        for name, (status, stage, reasons) in EXPECTED.items():
            row = decisions[name]
            assert (row["status"], row["stage"], row["reasons"]) == (status, stage, reasons), name
            assert row["node_id"]
        assert decisions["missing_key.jpg"]["filter_attempts"] == 2
        assert "zoomed-in" in decisions["missing_key.jpg"]["error"]
        assert (
            decisions["retried.jpg"]["filter_attempts"] == 2 and decisions["keep.jpg"]["filter_attempts"] == 1
        )
        assert json.loads(decisions["zoomed.jpg"]["filter_verdict"])["zoomed-in"] == "somewhat zoomed-in"
        assert (decisions["rotated.jpg"]["width"], decisions["rotated.jpg"]["height"]) == (240, 334)
        assert (decisions["huge.jpg"]["width"], decisions["huge.jpg"]["height"]) == (4032, 3024)
        assert decisions["huge.jpg"]["model_width"] * decisions["huge.jpg"]["model_height"] <= BUDGET

        # The cheap checks stopped the blurred, dark and broken files before any model call.
        filter_requests, goal_requests = requests_of(server, "filter"), requests_of(server, "goals")
        seen = Counter(r.images()[0][1].size for r in filter_requests)
        assert sum(seen.values()) == 16 + 3  # 16 images passed the checks; 3 were asked twice
        assert not {345, 346, 347, 100} & {w for w, _ in seen}
        assert len(goal_requests) == 12 + 1  # 12 kept by the filter; the unparseable goals asked twice
        sizes = {r.images()[0][1].size for r in filter_requests}
        assert (240, 334) in sizes and all(w * h <= BUDGET for w, h in sizes)
        received = {
            r.images()[0][1].width: np.asarray(r.images()[0][1].convert("RGB"), dtype=float)
            for r in filter_requests
        }
        assert (received[342][:40, :60] > 245).all()  # RGBA: the transparent corner is white
        assert 60 < received[344].mean() < 200  # 16-bit: rescaled, not saturated
        assert np.abs(received[333] - np.asarray(scene(333, 7), dtype=float)).mean() < 12  # CMYK colours

        pairs = read_shards(str(run_dir / "pairs")).to_pylist()
        assert len(pairs) == 10 * 3 + 2 == len({p["pair_id"] for p in pairs})
        grey = [p for p in pairs if p["image_path"].endswith("grey.jpg")]
        assert sorted(p["request_index"] for p in grey) == [1, 3]
        first = next(p for p in pairs if p["image_path"].endswith("keep.jpg") and p["request_index"] == 1)
        assert first["request"] == "User_Input 1 text" and first["robot_response"] == "Robot_Response 1 text"
        assert first["reference_plan"] == "1. Navigate to the Counter\n2. Pick up item 1\n3. Bring it back"
        assert first["category"] == "kitchen" and first["source"] == "places365-train" and first["node_id"]

        # The distill job reads the pairs folder unchanged.
        def columns(rows):
            return sorted(tuple(r[c] for c in PAIR_COLUMNS) for r in rows)

        assert columns(read_pairs(str(run_dir / "pairs")).take_all()) == columns(pairs)

        totals = summary["totals"]
        assert (
            totals["decisions"],
            totals["kept"],
            totals["filtered"],
            totals["errors"],
            totals["pairs"],
        ) == (23, 11, 5, 7, 32)
        assert totals["by_category"]["kitchen"] == {
            "selected": 7,
            "kept": 2,
            "filtered": 2,
            "error": 3,
            "keep_rate": 2 / 7,
        }
        usage = summary["this_run"]["usage"]
        assert usage["filter"]["calls"] == 19 and usage["goals"]["calls"] == 13
        assert usage["filter"]["prompt_tokens"] > 0 and usage["goals"]["cost_usd"] > 0
        assert summary["categories"]["paper_categories_without_folder"][0] == "aquatic theater"

        # A rerun finds everything done: no image is read again, no model is called.
        n_requests = len(server.requests)
        again = run(run_dir, f"input={places}", *api)
        assert again["this_run"]["processed"] == 0 and again["already_done"] == 23
        assert len(server.requests) == n_requests

        # A run that died after writing some pairs but before their decisions: those images are redone once.
        lost = list_shards(str(run_dir / "decisions"))[0]
        lost_ids = set(pq.read_table(lost).column("image_id").to_pylist())
        Path(lost).unlink()
        redone = run(run_dir, f"input={places}", *api)
        assert redone["this_run"]["processed"] == len(lost_ids)
        assert redone["orphan_pairs_removed"] == sum(
            decisions[n]["n_pairs"] or 0 for n in decisions if decisions[n]["image_id"] in lost_ids
        )
        final = read_shards(str(run_dir / "decisions"))
        assert sorted(final.column("image_id").to_pylist()) == sorted(
            r["image_id"] for r in decisions.values()
        )
        pairs = read_shards(str(run_dir / "pairs")).column("pair_id").to_pylist()
        assert len(pairs) == len(set(pairs)) == 32


@pytest.mark.timeout(120)
def test_parquet_with_image_bytes_and_no_filter(ray_local, tmp_path):
    good = data.encode(data.scene(300, 240, 1))
    dark = data.encode(data.dark(data.scene(300, 240, 2)))
    blobs, paths = pa.array([good, data.corrupt_bytes(), dark]), pa.array(["a.jpg", "b.jpg", "c.jpg"])
    images = pa.StructArray.from_arrays([blobs, paths], ["bytes", "path"])
    pq.write_table(pa.table({"image_bytes": images, "category": ["den"] * 3}), tmp_path / "in.parquet")
    with FakeOpenAIServer(responder=PaperFormatServer()) as server:
        args = [f"input={tmp_path / 'in.parquet'}", f"models.0.openai.base_url={server.base_url}"]
        summary = run(tmp_path / "run", *args, "filter.enabled=false")
        assert len(requests_of(server, "filter")) == 0 and len(requests_of(server, "goals")) == 1
    totals = summary["totals"]
    assert summary["format"] == "parquet"
    assert (totals["kept"], totals["filtered"], totals["errors"]) == (1, 1, 1)
    kept = [r for r in read_shards(str(tmp_path / "run" / "decisions")).to_pylist() if r["status"] == "kept"]
    assert kept[0]["filter_attempts"] is None and kept[0]["goal_attempts"] == 1
    pairs = read_pairs(str(tmp_path / "run" / "pairs")).take_all()
    assert len(pairs) == 3 and all(p["image_bytes"] == good for p in pairs)
    assert Image.open(io.BytesIO(pairs[0]["image_bytes"])).size == (300, 240)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_tiny_model_filter_records_unparseable_replies_as_errors(ray_local, tiny_qwen_path, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        (folder / f"{i}.jpg").write_bytes(data.encode(data.scene(300 + i, 240, i)))
    summary = run(
        tmp_path / "run",
        f"input={folder}",
        f"model={tiny_qwen_path}",
        "engine=transformers",
        "models.0.num_cpus=0.5",
        "filter.retries=1",
        "filter.max_tokens=8",
    )
    rows = read_shards(str(tmp_path / "run" / "decisions")).to_pylist()
    assert [(r["status"], r["stage"], r["reasons"]) for r in rows] == [
        ("error", "filter", ["filter_invalid_reply"])
    ] * 2
    assert all(
        r["filter_attempts"] == 2 and r["filter_prompt_tokens"] > 0 and r["filter_model"] for r in rows
    )
    assert summary["totals"]["pairs"] == 0 and summary["this_run"]["usage"]["goals"]["calls"] == 0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_benchmark_suite_at_a_tiny_scale(ray_local):
    from benchmarks import prepare

    report = prepare.run(scale=0.01, reps=1)
    assert list(report["sizes"]) == ["10", "100"]
    assert report["sizes"]["100"]["outcome"] == {"kept": 83, "filtered": 15, "errors": 2, "pairs": 249}
    for entry in report["sizes"].values():
        assert entry["images_per_s"] > 0 and entry["peak"]["total_mb"] > entry["peak"]["driver_mb"] > 0
    small, large = (report["sizes"][n]["peak"]["total_mb"] for n in ("10", "100"))
    ratio = report["peak_ratio_large_to_small"]["total_mb"]
    assert ratio == pytest.approx(large / small, abs=1e-3)
    assert report["target_ratio"] == 1.3 and report["meets_target"] is (ratio <= 1.3)


@pytest.mark.timeout(240)
def test_an_object_store_output_dir_holds_the_run_and_resumes(ray_local, places, tmp_path):
    from selfrevision.environment import scoped_environ
    from tests.support.object_store import s3_endpoint

    with s3_endpoint("runs") as env, scoped_environ(env), FakeOpenAIServer(responder=PaperFormatServer()) as server:
        args = ["output_dir=s3://runs/prepare", "run_name=r", "wandb.mode=disabled", "progress=false",
                f"input={places}", f"models.0.openai.base_url={server.base_url}", "filter.retries=1",
                "goals.retries=1"]
        assert run_job("prepare", PrepareConfig, run_prepare, args, object_store_output=True) == 0
        decisions = read_shards("s3://runs/prepare/r/decisions")
        pairs = read_shards("s3://runs/prepare/r/pairs")
        assert sorted(Path(p).name for p in decisions.column("image_path").to_pylist()) == sorted(EXPECTED)
        assert pairs.num_rows == 10 * 3 + 2
        fs, root = pafs.FileSystem.from_uri("s3://runs/prepare/r")
        with fs.open_input_stream(f"{root}/summary.json") as handle:
            assert json.loads(handle.read())["status"] == "ok"
        with fs.open_input_stream(f"{root}/config.yaml") as handle:
            assert b"output_dir: s3://runs/prepare" in handle.read()
        calls = len(server.requests)

        # The same run again: every image is already decided, in the bucket; nothing is asked twice.
        assert run_job("prepare", PrepareConfig, run_prepare, args, object_store_output=True) == 0
        assert len(server.requests) == calls
        assert read_shards("s3://runs/prepare/r/decisions").num_rows == decisions.num_rows
        assert read_shards("s3://runs/prepare/r/pairs").num_rows == pairs.num_rows

        # No bucket: one clear line and exit 2, before any work.
        missing = [a.replace("s3://runs/", "s3://no-such-bucket/") for a in args]
        assert run_job("prepare", PrepareConfig, run_prepare, missing, object_store_output=True) == 2
