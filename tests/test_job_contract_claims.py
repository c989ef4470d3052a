"""The README's job contract, run as a user runs the jobs (``python jobs/<job>.py``).

Exit codes and ``summary.json`` on failure; error rows for unusable inputs; an ``s3://`` input;
and an API key that reaches the server but no file of the run and no line the job prints, even
when the server echoes it back in an error.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from selfrevision.io import read_shards
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest
from tests.fixtures import prepare_data as data
from tests.fixtures.prepare_replies import PaperFormatServer
from tests.support.jobs import run_job_process

KEY_ENV = "SELFREVISION_TEST_API_KEY"
KEY = "sk-contract-5ecret-never-written"
API = {KEY_ENV: KEY}


def echo_key(request: RecordedRequest) -> tuple[int, str]:
    """A server that quotes the credential it was sent in its error, as real APIs partly do."""
    return 401, f"Incorrect API key provided: {request.headers['authorization']}"


def assert_key_nowhere(run_dir: Path, *streams: str) -> None:
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    assert files
    for path in files:
        assert KEY.encode() not in path.read_bytes(), f"the API key is in {path}"
    for text in streams:
        assert KEY not in text


@pytest.mark.timeout(120)
def test_a_config_error_exits_2_with_one_sentence_naming_the_key(tmp_path):
    for override, message in [
        ("wandb.mdoe=offline", "distill: unknown key 'wandb.mdoe'; valid keys here: entity, mode, project, tags"),
        ("limit=lots", "distill: key 'limit': got 'lots' (str); expected input should be a valid integer, "
                       "unable to parse string as an integer"),
    ]:
        proc = run_job_process("distill", f"output_dir={tmp_path}", override, timeout=100)
        assert proc.returncode == 2
        assert proc.stderr.strip() == message  # one line, no traceback
    assert not list(tmp_path.iterdir())  # nothing was started


@pytest.mark.slow
@pytest.mark.timeout(360)
def test_a_run_time_failure_exits_1_and_the_summary_says_why(tmp_path, tiny_qwen_path):
    # A checkpoint every up-front check accepts whose weights are cut short: it fails in the replica.
    broken = tmp_path / "broken-checkpoint"
    shutil.copytree(tiny_qwen_path, broken)
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    proc = run_job_process("distill", f"output_dir={tmp_path}", "run_name=fails", "limit=1", "loop.strategy=p0",
                           f"models.0.path={broken}", "models.0.num_cpus=0.5", "ray.task_num_cpus=0.1",
                           "wandb.mode=disabled", timeout=300)
    assert proc.returncode == 1, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "fails" / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["job"] == "distill"
    assert "safetensors" in summary["error"].lower() or "broken-checkpoint" in summary["error"], summary["error"]
    assert (tmp_path / "fails" / "config.yaml").is_file()
    assert proc.stdout.strip().endswith(f"distill: failed; outputs in {tmp_path / 'fails'}")


def png(width: int, height: int, seed: int) -> bytes:
    buffer = io.BytesIO()
    data.scene(width, height, seed).save(buffer, format="PNG")
    return buffer.getvalue()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_distill_from_s3_ends_every_input_as_a_row_and_never_writes_the_key(tmp_path):
    from tests.support.object_store import s3_endpoint

    good, large = png(64, 48, 1), png(200, 200, 2)
    pairs = pa.table({
        "pair_id": ["good", "long", "large", "echo"],
        "request": ["Put the cup away", "Tidy " * 20, "Move the box", "Echo the key"],
        "image_bytes": [good, good, large, png(66, 48, 3)],
    })
    buffer = io.BytesIO()
    pq.write_table(pairs, buffer)

    def reply(request: RecordedRequest):
        return echo_key(request) if "Echo the key" in " ".join(request.texts()) else "<plan>1. Look around</plan>"

    with s3_endpoint("data") as s3, FakeOpenAIServer(responder=reply) as server:
        import boto3

        boto3.client("s3", endpoint_url=s3["AWS_ENDPOINT_URL"], region_name="us-east-1",
                     aws_access_key_id="testing", aws_secret_access_key="testing").put_object(
            Bucket="data", Key="pairs/part-0.parquet", Body=buffer.getvalue())
        proc = run_job_process(
            "distill", f"output_dir={tmp_path}", "run_name=s3", "input=s3://data/pairs", "loop.strategy=p0",
            "max_request_chars=60", "max_decode_pixels=20000", "wandb.mode=offline", "ray.task_num_cpus=0.1",
            f"models=[{{name: api, engine: openai, path: gpt-4o, num_cpus: 0.5, openai: {{base_url: "
            f"'{server.base_url}', api_key_env: {KEY_ENV}, max_retries: 0}}}}]",
            env={**s3, **API}, timeout=240)
        assert proc.returncode == 0, proc.stderr[-4000:]
        assert server.requests and all(r.headers["authorization"] == f"Bearer {KEY}" for r in server.requests)
    rows = {r["pair_id"]: r for r in read_shards(str(tmp_path / "s3" / "api" / "shards")).to_pylist()}
    assert set(rows) == {"good", "long", "large", "echo"}
    assert rows["good"]["error"] is None and rows["good"]["p0"] == "1. Look around"
    assert rows["long"]["error"] == "request_too_long: 99 > 60 characters"
    assert rows["large"]["error"].startswith("image_too_large:") and "200x200 exceeds 20000" in rows["large"]["error"]
    assert rows["echo"]["error"] and "Incorrect API key provided" in rows["echo"]["error"]
    summary = json.loads((tmp_path / "s3" / "api" / "summary.json").read_text())
    assert summary["error_reasons"]["request_too_long"] == 1 and summary["error_reasons"]["image_too_large"] == 1
    assert (summary["input"], summary["done"], summary["ok"]) == (4, 4, 1)
    assert list((tmp_path / "s3" / "wandb").rglob("*.wandb"))  # the tracking files are among those searched
    assert_key_nowhere(tmp_path / "s3", proc.stdout, proc.stderr)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_prepare_never_writes_the_key(tmp_path):
    folder = tmp_path / "photos" / "kitchen"
    folder.mkdir(parents=True)
    for width in (330, 350):  # 350: the server answers with the key in its error
        (folder / f"{width}.jpg").write_bytes(data.encode(data.scene(width, 240, width)))
    paper = PaperFormatServer()

    def reply(request: RecordedRequest):
        return echo_key(request) if request.images()[0][1].width == 350 else paper(request)

    with FakeOpenAIServer(responder=reply) as server:
        proc = run_job_process(
            "prepare", f"input={tmp_path / 'photos'}", f"output_dir={tmp_path}", "run_name=prep",
            "wandb.mode=offline", "progress=false", f"models.0.openai.base_url={server.base_url}",
            f"models.0.openai.api_key_env={KEY_ENV}", "models.0.openai.max_retries=0", env=API, timeout=240)
        assert proc.returncode == 0, proc.stderr[-4000:]
        assert server.requests and all(r.headers["authorization"] == f"Bearer {KEY}" for r in server.requests)
    decisions = {Path(r["image_path"]).name: r for r in read_shards(str(tmp_path / "prep" / "decisions")).to_pylist()}
    assert decisions["330.jpg"]["status"] == "kept" and decisions["350.jpg"]["status"] == "error"
    assert "Incorrect API key provided" in decisions["350.jpg"]["error"]
    assert len(read_shards(str(tmp_path / "prep" / "pairs"))) == 3
    assert_key_nowhere(tmp_path / "prep", proc.stdout, proc.stderr)
