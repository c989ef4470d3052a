"""``ray.address``: a job never joins a cluster it was not pointed at.

Ray's own ``ray.init()`` (no address) joins the cluster that ``ray start`` last recorded in its
temp dir. Here a foreign single-node cluster is up and recorded in the temp dir this test's jobs
see (``RAY_TMPDIR``), exactly the situation of a machine where someone left ``ray start`` running.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from selfrevision.io import read_shards
from selfrevision.runtime import ray_address
from tests.fakes.openai_server import FakeOpenAIServer
from tests.support.jobs import run_job_process
from tests.support.ray_cluster import local_cluster


def test_address_rule(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert ray_address(None) == "local"
    assert ray_address("auto") == "auto"
    monkeypatch.setenv("RAY_ADDRESS", "http://10.0.0.1:8265")  # as `ray job submit` runs the entry point
    assert ray_address(None) == "http://10.0.0.1:8265"
    assert ray_address("10.0.0.2:6379") == "10.0.0.2:6379"


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_a_job_with_null_address_runs_on_its_own_instance_beside_a_foreign_cluster(tmp_path):
    with local_cluster(head_cpus=1) as foreign, FakeOpenAIServer(responder=lambda r: "<plan>1. Look</plan>") as api:
        env = {"RAY_TMPDIR": foreign.env["CLUSTER_DIR"]}
        [foreign_node] = foreign.node_ids("head")
        # The precondition that makes this test mean something: plain ray.init() here joins the foreign cluster.
        probe = subprocess.run(
            [sys.executable, "-c", "import ray; ray.init(logging_level='ERROR'); "
             "print(ray.get_runtime_context().get_node_id())"],
            env={**foreign.env, **env}, capture_output=True, text=True, timeout=120, check=True)
        assert probe.stdout.split()[-1] == foreign_node

        proc = run_job_process(
            "distill", f"output_dir={tmp_path}", "run_name=own", "limit=3", "loop.strategy=p0",
            "wandb.mode=disabled", "ray.address=null", "ray.num_cpus=2", "ray.task_num_cpus=0.1",
            f"models=[{{name: api, engine: openai, path: gpt-4o, num_cpus: 0.5, "
            f"openai: {{base_url: '{api.base_url}'}}}}]",
            env={**foreign.env, **env}, timeout=300)
        assert proc.returncode == 0, proc.stderr[-4000:]
        assert json.loads((tmp_path / "own" / "summary.json").read_text())["status"] == "ok"
        rows = read_shards(str(tmp_path / "own" / "api" / "shards")).to_pylist()
        assert len(rows) == 3 and all(r["error"] is None for r in rows)
        nodes = {r["node_id"] for r in rows}
        assert len(nodes) == 1 and foreign_node not in nodes  # its own instance did the work
        assert foreign.node_ids("head") == [foreign_node]  # and the foreign cluster is still up, untouched
