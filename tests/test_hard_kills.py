"""Hard kills and a flaky object store: every example, image and pair still ends exactly once.

Each job runs as a user runs it, ``python jobs/<job>.py`` in its own process (its own local Ray
instance), and is SIGKILLed at a pause point of :mod:`selfrevision.io.faults` (the process that
reaches it waits there, so the state at the kill is asserted, not hoped for), then run again with
the same ``run_name``:

- the distill driver: while its replica, model loaded, waits before its first batch (no shard);
  with exactly 4 shards written and the 5th waiting; and during the final de-duplication, one
  shard rewritten and the rest not;
- a distill replica (the actor's process), before its first batch and again with exactly 3 shards
  written: Ray Data restarts the actor and reruns its batches, so the same run finishes;
- the prepare driver with exactly 3 images decided: the rerun asks the model nothing about them,
  and never reads them (their files are deleted before it starts).

A killed driver's local Ray (GCS, raylet, workers: all its descendants) is killed with it, by pid.
A cross-batch duplicate (a shard of an earlier attempt with other batch boundaries) is planted
between runs, and ``duplicates_removed`` is asserted. After the last run every shard is read:
no id twice, every input id once, no temporary file left. Worker-node loss is in
``tests/test_cluster_jobs.py``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import psutil
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest

from selfrevision.environment import scoped_environ
from selfrevision.io import ShardWriter, list_shards, read_shards
from selfrevision.io.faults import PAUSE_DIR_ENV, PAUSE_ENV, disarm, paused_pids
from tests.fakes.openai_server import FakeOpenAIServer
from tests.fixtures import prepare_data
from tests.fixtures.prepare_replies import PaperFormatServer
from tests.support.flaky_proxy import flaky_proxy
from tests.support.object_store import s3_endpoint

REPO = Path(__file__).resolve().parents[1]
MODEL = "tiny-qwen2.5-vl"
DISTILL = ["loop.strategy=p0", "loop.max_tokens=8", "examples_per_batch=1", "models.0.num_cpus=0.5",
           "ray.task_num_cpus=0.1", "ray.num_cpus=2", "wandb.mode=disabled"]


class Job:
    """``python jobs/<job>.py ARGS`` in its own session, output to files; killed by pid, never by name."""

    def __init__(self, logs: Path, script: str, *args: str, env: dict[str, str] | None = None):
        self.logs = logs
        self.pauses = logs / "pauses"  # where its processes say they wait at a pause point
        self.pauses.mkdir(parents=True, exist_ok=True)
        environ = {**os.environ, "HF_HUB_OFFLINE": "1", "RAY_USAGE_STATS_ENABLED": "0",
                   PAUSE_DIR_ENV: str(self.pauses), **(env or {})}
        environ.pop("RAY_ADDRESS", None)  # its own local instance, never a cluster it finds
        with open(logs / "stdout", "wb") as out, open(logs / "stderr", "wb") as err:
            self.proc = subprocess.Popen([sys.executable, script, *args], cwd=REPO, env=environ, stdout=out,
                                         stderr=err, start_new_session=True)

    def stderr(self) -> str:
        return (self.logs / "stderr").read_text(errors="replace")

    def tree(self) -> list[psutil.Process]:
        try:
            return psutil.Process(self.proc.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            return []

    def replicas(self) -> list[psutil.Process]:
        """The processes of the job's distill actors (Ray names them after the class they run)."""
        found = []
        for proc in self.tree():
            try:
                if "DistillWorker" in " ".join(proc.cmdline()):
                    found.append(proc)
            except psutil.Error:
                pass
        return found

    def wait_for(self, what: str, condition, timeout: float = 240):
        deadline = time.time() + timeout
        while time.time() < deadline:
            value = condition()
            if value:
                return value
            assert self.proc.poll() is None, f"the job ended ({self.proc.returncode}) before {what}:\n" \
                                             f"{self.stderr()[-4000:]}"
            time.sleep(0.1)
        self.kill()
        raise AssertionError(f"no {what} within {timeout} s:\n{self.stderr()[-4000:]}")

    def wait_for_pause(self, point: str, timeout: float = 240) -> int:
        """The pid of the one process of this job waiting at ``point``."""
        pids = self.wait_for(f"a process paused at {point}", lambda: paused_pids(self.pauses, point), timeout)
        assert len(pids) == 1, f"{len(pids)} processes paused at {point}"
        return pids[0]

    def kill(self) -> None:
        """SIGKILL the driver, then at once what it started (its local Ray: GCS, raylet, workers),
        which shares its session; one last sweep by session id catches anything already reparented."""
        self.proc.kill()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        rest = []
        for proc in psutil.process_iter():
            with contextlib.suppress(psutil.Error, OSError):
                if os.getsid(proc.pid) == self.proc.pid:
                    proc.kill()
                    rest.append(proc)
        deadline = time.time() + 30
        while any(_alive(p) for p in rest) and time.time() < deadline:
            time.sleep(0.1)

    def finish(self, timeout: float = 300) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"the job did not end within {timeout} s:\n{self.stderr()[-4000:]}") from None

    def __enter__(self) -> Job:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:  # a failed assertion: leave nothing running
            self.kill()


def _alive(proc: psutil.Process) -> bool:
    """Still running: a killed process whose parent died may stay a zombie until init reaps it."""
    try:
        return proc.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def distill(logs: Path, out: Path | str, run: str, n: int, *extra: str, env: dict[str, str] | None = None) -> Job:
    return Job(logs, "jobs/distill.py", f"output_dir={out}", f"run_name={run}", f"limit={n}", *DISTILL, *extra,
               env=env)


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp"))


def assert_exactly_once(shards: str, n: int, id_column: str = "example_id") -> list[dict]:
    """Every shard read: ``n`` rows, ``n`` distinct ids, no error rows."""
    rows = read_shards(shards).to_pylist()
    ids = [r[id_column] for r in rows]
    assert len(ids) == n and len(set(ids)) == n, f"{len(ids)} rows, {len(set(ids))} distinct ids, want {n}"
    assert [r.get("error") for r in rows] == [None] * n
    return rows


def plant_cross_batch_duplicates(shards: Path, groups: list[list[int]]) -> int:
    """Write finished rows again in shards of other batch boundaries (what a batch retried with
    other boundaries leaves); returns how many rows were added."""
    table = read_shards(str(shards))
    writer = ShardWriter(str(shards), schema=table.schema)
    for group in groups:
        writer.write(table.take(group))
    return sum(len(g) for g in groups)


def test_a_dedup_killed_between_write_and_rename_leaves_only_a_temporary(tmp_path, monkeypatch):
    """The dedup rewrites a shard as a dot-file temporary, then renames it: killed in between, it
    leaves a file readers skip and the next run's ``remove_temporaries`` clears."""
    from selfrevision.io import deduplicate_shards, remove_temporaries

    writer = ShardWriter(str(tmp_path))
    writer.write([{"example_id": "a", "v": 1}, {"example_id": "b", "v": 1}])
    writer.write([{"example_id": "b", "v": 2}, {"example_id": "c", "v": 2}])

    write = pq.write_table

    def write_then_die(table, where, **kwargs):
        write(table, where, **kwargs)
        raise KeyboardInterrupt  # the process dies here: the temporary complete, not yet renamed

    monkeypatch.setattr(pq, "write_table", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        deduplicate_shards(str(tmp_path))
    assert len(temporaries(tmp_path)) == 1 and read_shards(str(tmp_path)).num_rows == 4
    monkeypatch.undo()
    assert remove_temporaries(str(tmp_path)) == 1 and temporaries(tmp_path) == []
    assert deduplicate_shards(str(tmp_path)) == 1
    assert sorted(read_shards(str(tmp_path)).column("example_id").to_pylist()) == ["a", "b", "c"]


def test_s3_attempts_come_from_aws_max_attempts(monkeypatch):
    from selfrevision.errors import ConfigError
    from selfrevision.io.filesystems import resolve_filesystem

    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "0")
    with pytest.raises(ConfigError, match="AWS_MAX_ATTEMPTS: got '0'"):
        resolve_filesystem("s3://bucket/runs?region=us-east-1")
    # The file system keeps no readable record of its retry strategy: record the attempts it is made with.
    attempts, strategy = [], pafs.AwsStandardS3RetryStrategy
    monkeypatch.setattr(pafs, "AwsStandardS3RetryStrategy",
                        lambda max_attempts: attempts.append(max_attempts) or strategy(max_attempts=max_attempts))
    monkeypatch.delenv("AWS_MAX_ATTEMPTS")
    fs, path = resolve_filesystem("s3://bucket/runs?region=us-east-1")
    assert (fs.type_name, fs.region, path) == ("s3", "us-east-1", "bucket/runs")
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "4")
    resolve_filesystem("s3://bucket/runs?region=us-east-1")
    assert attempts == [10, 4]  # docs/distill.md's default, then the variable's value


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_driver_killed_before_the_first_shard_mid_run_and_during_dedup(tmp_path, tiny_qwen_path):
    out, n = tmp_path / "runs", 12
    shards = out / "kill" / MODEL / "shards"

    # 1. Before the first shard: the replica has loaded its model and waits before its first batch.
    with distill(tmp_path / "logs-1", out, "kill", n, env={PAUSE_ENV: "replica"}) as job:
        paused = job.wait_for_pause("replica")
        assert paused in {p.pid for p in job.replicas()}, "the replica's own process waits"
        job.kill()
    assert list_shards(str(shards)) == []

    # 2. Mid-run: resumed, then killed with exactly 4 shards written and the replica's next write waiting.
    with distill(tmp_path / "logs-2", out, "kill", n, env={PAUSE_ENV: "write:shards@4"}) as job:
        assert job.wait_for_pause("write:shards") in {p.pid for p in job.replicas()}
        job.kill()
    partial = read_shards(str(shards), columns=["example_id"]).column("example_id").to_pylist()
    assert len(list_shards(str(shards))) == 4 and len(set(partial)) == len(partial) == 4  # examples_per_batch=1

    # An earlier attempt's late shards with other batch boundaries: four finished ids now twice.
    # Two such shards take the dedup at least two steps, whatever the name order.
    planted = plant_cross_batch_duplicates(shards, [[0, 1], [2, 3]])

    # 3. During the final de-duplication: paused after its first step, with duplicates still there.
    with distill(tmp_path / "logs-3", out, "kill", n, env={PAUSE_ENV: "dedup"}) as job:
        assert job.wait_for_pause("dedup") == job.proc.pid  # the driver de-duplicates
        job.kill()
    on_disk = read_shards(str(shards), columns=["example_id"]).column("example_id").to_pylist()
    assert len(set(on_disk)) == n and n < len(on_disk) < n + planted, "killed halfway through the dedup"
    assert not (out / "kill" / MODEL / "summary.json").exists()

    # 4. The resubmission finishes: nothing left to run, the rest of the duplicates removed.
    with distill(tmp_path / "logs-4", out, "kill", n) as job:
        assert job.finish() == 0, job.stderr()[-4000:]
    rows = assert_exactly_once(str(shards), n)
    assert pq.read_table(str(shards)).num_rows == n  # what any parquet reader of the folder sees
    assert temporaries(shards) == []
    summary = json.loads((out / "kill" / MODEL / "summary.json").read_text())
    assert summary["duplicates_removed"] == len(on_disk) - n > 0
    assert summary["processed_this_run"] == 0 and summary["done"] == n
    assert json.loads((out / "kill" / "summary.json").read_text())["status"] == "ok"
    # Each run is its own local Ray node: run 2 wrote 4 rows (the planted copies are of those), run 3 the other 8.
    assert sorted(Counter(r["node_id"] for r in rows).values()) == [4, n - 4]
    assert all(r["final_plan"] is not None for r in rows)


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_a_killed_replica_is_restarted_and_the_same_run_finishes(tmp_path, tiny_qwen_path):
    out, n = tmp_path / "runs", 8
    shards = out / "replica" / MODEL / "shards"
    with distill(tmp_path / "logs", out, "replica", n, env={PAUSE_ENV: "replica,write:shards@3"}) as job:
        # 1. The first replica, model loaded, waits before its first batch: killed there.
        first = job.wait_for_pause("replica")
        assert first in {p.pid for p in job.replicas()} and list_shards(str(shards)) == []
        disarm(job.pauses, "replica")  # before the kill: its restart must not wait there again
        psutil.Process(first).kill()
        # 2. The restarted replica writes exactly 3 shards, its next write waits: killed there.
        second = job.wait_for_pause("write:shards")
        assert second != first and second in {p.pid for p in job.replicas()}
        assert len(list_shards(str(shards))) == 3
        disarm(job.pauses, "write:shards")
        psutil.Process(second).kill()
        # Ray Data's actors restart without limit and rerun a lost actor's batches, so no resubmission.
        assert job.finish() == 0, job.stderr()[-4000:]
    assert_exactly_once(str(shards), n)
    assert temporaries(shards) == []
    summary = json.loads((out / "replica" / MODEL / "summary.json").read_text())
    assert summary["processed_this_run"] == n and summary["duplicates_removed"] == 0


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_prepare_killed_mid_run_resumes_without_reading_decided_images(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    n = 10
    for i in range(n):  # widths unique: the fake server and this test tell the images apart by width
        (photos / f"{i}.jpg").write_bytes(prepare_data.encode(prepare_data.scene(360 + i, 240, i)))
    # A path list: listing it reads no image, so an image the rerun reads must exist.
    listing = tmp_path / "images.txt"
    listing.write_text("".join(f"{photos / f'{i}.jpg'}\n" for i in range(n)))
    out = tmp_path / "runs"
    run_dir = out / "prep"
    with FakeOpenAIServer(responder=PaperFormatServer()) as server:
        args = [f"input={listing}", f"output_dir={out}", "run_name=prep", f"models.0.openai.base_url={server.base_url}",
                "models.0.batch_size=1", "models.0.openai.max_concurrency=1", "checks.batch_size=1",
                "checks.num_cpus=0.1", "output.shard_rows=1", "filter.retries=0", "goals.retries=0",
                "progress=false", "wandb.mode=disabled", "ray.num_cpus=2"]
        with Job(tmp_path / "logs-1", "jobs/prepare.py", *args, env={PAUSE_ENV: "write:decisions@3"}) as job:
            assert job.wait_for_pause("write:decisions") == job.proc.pid  # the driver writes the shards
            job.kill()
        decided = {r["image_id"]: r for r in read_shards(str(run_dir / "decisions")).to_pylist()}
        assert len(list_shards(str(run_dir / "decisions"))) == len(decided) == 3
        assert len(read_shards(str(run_dir / "pairs"))) == 3 * 3  # an image's pairs are written before it
        decided_widths = {360 + int(Path(r["image_path"]).stem) for r in decided.values()}
        for r in decided.values():  # "done images are skipped before any byte is read": there are none to read
            Path(r["image_path"]).unlink()
        before = len(server.requests)

        with Job(tmp_path / "logs-2", "jobs/prepare.py", *args) as job:
            assert job.finish() == 0, job.stderr()[-4000:]
        asked = [r.images()[0][1].width for r in server.requests[before:]]
    assert not decided_widths & set(asked), "the rerun asked about images already decided"
    # Each image left is asked once by the filter and once for goals (every reply parses).
    assert sorted(asked) == sorted(w for w in range(360, 360 + n) if w not in decided_widths for _ in (0, 1))
    decisions = assert_exactly_once(str(run_dir / "decisions"), n, id_column="image_id")
    assert {d["status"] for d in decisions} == {"kept"}  # none of the deleted images became an error row
    pairs = read_shards(str(run_dir / "pairs")).to_pylist()
    assert len(pairs) == len({p["pair_id"] for p in pairs}) == 3 * n
    assert {p["image_id"] for p in pairs} == {d["image_id"] for d in decisions}
    assert temporaries(run_dir / "decisions") == [] and temporaries(run_dir / "pairs") == []
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["already_done"] == 3 and summary["this_run"]["processed"] == n - 3


@pytest.mark.slow
@pytest.mark.timeout(540)
def test_an_object_store_refusing_one_request_in_ten(tmp_path, tiny_qwen_path):
    """Behind a proxy answering 503 SlowDown to one request in ten (seeded): with a single attempt
    per request the run fails with exit 1, naming the store's refusal; with the default retries
    (``AWS_MAX_ATTEMPTS`` unset: 10 attempts) the resubmission finishes in one go, exactly once."""
    n = 6
    with s3_endpoint("runs") as store, flaky_proxy(store["AWS_ENDPOINT_URL"], fail_every=10, seed=0) as proxy:
        flaky = {**store, "AWS_ENDPOINT_URL": proxy.url}
        with distill(tmp_path / "logs-1", "s3://runs/out", "flaky", n, env={**flaky, "AWS_MAX_ATTEMPTS": "1"}) as job:
            code = job.finish()
        # The coin's first refusal (request 36 with seed 0) comes after the run started (its config.yaml
        # written): a run-time failure, exit 1 by the job contract (docs/job-contract.md), not 2 (a config
        # or input error).
        # The SDK names a refusal SLOW_DOWN from its body, or by status where it has none (a HEAD).
        assert code == 1 and re.search(r"AWS Error (SLOW_DOWN|UNKNOWN \(HTTP status 503\))", job.stderr()), \
            (code, proxy.refusals, job.stderr()[-4000:])
        refused_first = proxy.refused

        with distill(tmp_path / "logs-2", "s3://runs/out", "flaky", n, env=flaky) as job:
            assert job.finish() == 0, job.stderr()[-4000:]
        assert proxy.refused > refused_first, "the store refused none of the second run's requests"
        with scoped_environ(store):  # checked straight against the store, not through the proxy
            assert_exactly_once("s3://runs/out/flaky/tiny-qwen2.5-vl/shards", n)
            from selfrevision.io.filesystems import resolve_filesystem

            fs, root = resolve_filesystem("s3://runs/out/flaky")
            with fs.open_input_stream(f"{root}/summary.json") as handle:
                assert json.loads(handle.read())["status"] == "ok"
            stale = [f.path for f in fs.get_file_info(pafs.FileSelector(f"{root}/{MODEL}/shards"))
                     if f.base_name.startswith(".") or f.base_name.endswith(".tmp")]
            assert stale == []
    print(f"503s answered: {proxy.refused} of {proxy.refused + proxy.forwarded} requests")
