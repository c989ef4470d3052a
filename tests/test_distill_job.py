"""The distill job end to end: real Ray, the real tiny model, shards, resume, bad inputs, W&B."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
from PIL import Image

from selfrevision.io import list_shards, read_shards
from selfrevision.io.faults import PAUSE_DIR_ENV, PAUSE_ENV, paused_pids
from tests.support.ray_cluster import local_cluster
from tests.support.wandb_records import read_offline_run

REPO = Path(__file__).resolve().parents[1]
FAST = ["loop.max_tokens=8", "loop.verify.max_tokens=4", "models.0.num_cpus=0.5", "ray.task_num_cpus=0.1"]


def run_distill(output_dir: Path | str, *args: str, timeout: float = 420,
                env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "jobs/distill.py", f"output_dir={output_dir}", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **env} if env else None)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


def shard_rows(run_dir: Path, model: str = "tiny-qwen2.5-vl") -> list[dict]:
    return read_shards(str(run_dir / model / "shards")).to_pylist()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_models_in_parallel_with_tracking(tmp_path):
    models = ('models=[{name: qwen, path: "tiny:qwen2_5_vl", num_cpus: 0.5}, '
              '{name: gemma, path: "tiny:gemma3", num_cpus: 0.5}]')
    run_distill(tmp_path, "run_name=two", "limit=3", models, "wandb.mode=offline", "samples_to_log=2",
                *FAST[:2], "ray.task_num_cpus=0.1")
    run_dir = tmp_path / "two"
    for model in ("qwen", "gemma"):
        rows = shard_rows(run_dir, model)
        assert len(rows) == 3 and len({r["example_id"] for r in rows}) == 3
        assert all(r["error"] is None and r["model"] == model and r["strategy"] == "crv" for r in rows)
        assert all(r["n_calls"] >= 4 and json.loads(r["trace"])[0]["stage"] == "initial_plan" for r in rows)
        assert all(r["node_id"] for r in rows)
        summary = json.loads((run_dir / model / "summary.json").read_text())
        assert summary["done"] == 3 and summary["errors"] == 0 and summary["calls_per_example"] >= 4
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok" and set(summary["models"]) == {"qwen", "gemma"}
    assert (run_dir / "config.yaml").read_text().count("tiny:gemma3") == 1

    record = read_offline_run(run_dir)
    logged = {k for h in record["history"] for k in h}
    assert {"examples_per_s", "improved_rate", "calls_per_example"} <= logged
    assert "samples/_type" in logged and "samples/images/count" in logged  # the table and its images
    assert record["summary"]["qwen/done"] == 3
    loop = record["config"]["loop"]
    assert loop.get("value", loop)["strategy"] == "crv"
    tables = list(Path(record["media_dir"], "table").glob("samples_*.table.json"))
    table = json.loads(tables[0].read_text())
    assert table["columns"][:3] == ["image", "request", "p0"] and len(table["data"]) == 2


def write_image(path: Path, image: Image.Image, **kw) -> str:
    image.save(path, **kw)
    return str(path)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_bad_inputs_all_end_as_rows(tmp_path):
    d = tmp_path / "images"
    d.mkdir()
    base = Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 80, 3), dtype=np.uint8))
    good = write_image(d / "good.png", base)
    gray = write_image(d / "gray.png", base.convert("L"))
    rgba = write_image(d / "rgba.png", base.convert("RGBA"))
    cmyk = write_image(d / "cmyk.jpg", base.convert("CMYK"), format="JPEG")
    huge = write_image(d / "huge.png", Image.new("RGB", (6000, 6000), (90, 120, 30)))
    (d / "empty.png").write_bytes(b"")
    buffer = io.BytesIO()
    base.save(buffer, format="JPEG")
    (d / "corrupt.jpg").write_bytes(buffer.getvalue()[:150])
    rows = [(good, "Put the cup away"), (gray, "Tidy the table"), (rgba, "Stack the blocks"),
            (cmyk, "Wipe the counter"), (huge, "Move the box"), (str(d / "empty.png"), "Open the door"),
            (str(d / "corrupt.jpg"), "Close the fridge"), (str(d / "missing.png"), "Find my keys"),
            (good, "   "), (good, "Put the cup away")]  # the last one repeats the first: one result
    csv = tmp_path / "pairs.csv"
    csv.write_text("Image_Path,User_Input\n" + "\n".join(f'{p},"{r}"' for p, r in rows) + "\n")
    run_distill(tmp_path, "run_name=bad", f"input={csv}", "loop.strategy=p0", "wandb.mode=disabled", *FAST)
    out = {r["request"]: r for r in shard_rows(tmp_path / "bad")}
    assert len(out) == 9 and len(shard_rows(tmp_path / "bad")) == 9
    for request in ("Put the cup away", "Tidy the table", "Stack the blocks", "Wipe the counter", "Move the box"):
        assert out[request]["error"] is None and out[request]["n_calls"] == 1, out[request]["error"]
    assert out["Open the door"]["error"].startswith("image_empty_file")
    assert out["Close the fridge"]["error"].startswith("image_corrupt")
    assert out["Find my keys"]["error"].startswith("image_missing")
    assert out[""]["error"] == "empty_request"
    summary = json.loads((tmp_path / "bad" / "tiny-qwen2.5-vl" / "summary.json").read_text())
    assert summary["input"] == 10 and summary["done"] == 9 and summary["errors"] == 4
    assert summary["error_reasons"] == {"image_empty_file": 1, "image_corrupt": 1, "image_missing": 1,
                                        "empty_request": 1}


@contextlib.contextmanager
def output_store(kind: str, tmp_path: Path) -> Iterator[tuple[str, dict[str, str]]]:
    """An output_dir on local disk, or in a bucket of a real local S3 endpoint, and its environment."""
    if kind == "local":
        yield str(tmp_path), {}
        return
    from selfrevision.environment import scoped_environ
    from tests.support.object_store import s3_endpoint

    with s3_endpoint("runs") as env, scoped_environ(env):
        yield "s3://runs/distill", env


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("store", ["local", "s3"])
def test_rerun_skips_finished_examples(tmp_path, store):
    common = ["run_name=resume", "loop.strategy=p0", "wandb.mode=disabled", "examples_per_batch=2", *FAST]
    with output_store(store, tmp_path) as (output_dir, env):
        shards = f"{output_dir}/resume/tiny-qwen2.5-vl/shards"
        run_distill(output_dir, "limit=4", *common, env=env)
        first = {r["example_id"]: r["p0"] for r in read_shards(shards).to_pylist()}
        run_distill(output_dir, "limit=6", *common, env=env)
        rows = read_shards(shards).to_pylist()
        assert len(rows) == 6 and len({r["example_id"] for r in rows}) == 6
        assert all(first[r["example_id"]] == r["p0"] for r in rows if r["example_id"] in first)
        fs, root = pafs.FileSystem.from_uri(output_dir) if store == "s3" else (pafs.LocalFileSystem(), output_dir)
        with fs.open_input_stream(f"{root}/resume/tiny-qwen2.5-vl/summary.json") as handle:
            summary = json.loads(handle.read())
        assert summary["processed_this_run"] == 2 and summary["done"] == 6
        with fs.open_input_stream(f"{root}/resume/summary.json") as handle:
            assert json.loads(handle.read())["status"] == "ok"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_ray_job_submit_stop_and_resubmit_is_exactly_once(tmp_path):
    """Against a real `ray start --head` cluster: one clean submission, then one stopped midway (its
    replica waiting at the ``write:shards@2`` pause point of :mod:`selfrevision.io.faults`, so with
    exactly 2 of 10 shards written) and resubmitted under the same run name; every example ends in
    the shards exactly once."""
    out, pauses = tmp_path / "runs", tmp_path / "pauses"
    pauses.mkdir()
    common = [f"output_dir={out}", "wandb.mode=disabled", *FAST]
    with local_cluster(head_cpus=2) as cluster:
        cluster.submit("jobs/distill.py", "run_name=clean", "limit=3", "loop.strategy=p0", *common)
        rows = shard_rows(out / "clean")
        assert len(rows) == 3 and json.loads((out / "clean" / "summary.json").read_text())["status"] == "ok"

        job = ["jobs/distill.py", "run_name=stopped", "limit=10", "examples_per_batch=1", *common]
        first = cluster.submit(*job, wait=False, env_vars={PAUSE_ENV: "write:shards@2", PAUSE_DIR_ENV: str(pauses)})
        shards = out / "stopped" / "tiny-qwen2.5-vl" / "shards"
        deadline = time.time() + 400
        while not paused_pids(pauses, "write:shards"):
            assert cluster.status(first) in ("PENDING", "RUNNING"), cluster.logs(first)[-3000:]
            assert time.time() < deadline, "the replica did not reach its pause point within 400 s"
            time.sleep(1)
        assert len(list_shards(str(shards))) == 2
        cluster.stop(first)
        assert cluster.wait(first, timeout=120) == "STOPPED"
        assert len(list_shards(str(shards))) == 2  # the replica wrote nothing more on its way down
        cluster.submit(*job)  # no pause point armed
    rows = shard_rows(out / "stopped")
    ids = [r["example_id"] for r in rows]
    assert len(ids) == 10 and len(set(ids)) == 10
    assert all(r["error"] is None for r in rows)
    assert not [p for p in shards.iterdir() if p.name.startswith(".")], "no temporary files left behind"
    assert pq.read_table(str(shards)).num_rows == 10
