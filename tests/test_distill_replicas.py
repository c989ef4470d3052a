"""A distill replica keeps examples of several Ray Data batches in flight, and model pools autoscale.

Real local Ray, the real openai engine, a real local HTTP server that answers after a delay; the
server counts the requests it is handling at once. With two examples per batch and one replica,
more than two requests in flight can only come from examples of several batches at once.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipelines.actor_pool import model_pool
from pipelines.distill_job import run_distill
from selfrevision.config import load_config
from selfrevision.config.schema import ModelConfig
from selfrevision.distill.config import DistillConfig
from selfrevision.errors import ConfigError
from selfrevision.io import list_shards, read_shards
from selfrevision.paths import REPO_ROOT
from selfrevision.runtime import run_job
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest
from tests.support.pairs import write_pairs

EXAMPLES = 16
PER_BATCH = 2
MAX_ACTIVE = 8


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    return write_pairs(tmp_path_factory.mktemp("pairs"), EXAMPLES)


def reply(request: RecordedRequest) -> str:
    """Every critique/revision parses and every verify says yes: four calls per example."""
    text = " ".join(request.texts())
    if "Plan 2" in text:
        return "Yes."
    if text.startswith("You are revising"):
        return "<plan>1. Go to the cup.\n2. Put it in the sink.</plan>"
    return "<critic>Too short.</critic><plan>1. Go to the cup.</plan>"


def distill(run_dir: Path, server: FakeOpenAIServer, batches_in_flight: int) -> dict:
    args = [f"output_dir={run_dir.parent}", f"run_name={run_dir.name}", f"input={run_dir.parent / 'pairs'}",
            "wandb.mode=disabled", "ray.task_num_cpus=0.1", f"examples_per_batch={PER_BATCH}",
            "loop.strategy=crv", f"loop.max_active={MAX_ACTIVE}",
            "models=[{name: teacher, engine: openai, path: gpt-4o, num_cpus: 0.25}]",
            f"models.0.openai.base_url={server.base_url}", "models.0.openai.max_concurrency=16",
            f"models.0.max_concurrent_batches={batches_in_flight}"]
    assert run_job("distill", DistillConfig, run_distill, args) == 0
    return json.loads((run_dir / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_one_replica_runs_examples_of_several_batches_at_once_and_writes_each_batch_once(
        ray_local, pairs, tmp_path):
    (tmp_path / "pairs").symlink_to(pairs)
    with FakeOpenAIServer(reply, delay_s=0.15) as server:
        summary = distill(tmp_path / "many", server, batches_in_flight=4)
        busy = server.max_in_flight
    shards = str(tmp_path / "many" / "teacher" / "shards")
    rows = read_shards(shards).to_pylist()
    assert len(rows) == EXAMPLES and len({r["example_id"] for r in rows}) == EXAMPLES
    assert all(r["error"] is None and r["n_calls"] == 4 and r["improved"] and r["node_id"] for r in rows)
    # One atomic shard per Ray Data batch, written when its last example finished.
    assert len(list_shards(shards)) == EXAMPLES // PER_BATCH
    assert PER_BATCH < busy <= MAX_ACTIVE  # several batches' examples at once, never past max_active
    assert summary["models"]["teacher"]["done"] == EXAMPLES

    # Resume: nothing is asked again, nothing is written twice.
    with FakeOpenAIServer(reply) as again:
        summary = distill(tmp_path / "many", again, batches_in_flight=4)
        assert again.requests == []
    assert summary["models"]["teacher"]["processed_this_run"] == 0 and len(read_shards(shards)) == EXAMPLES

    # The contender: one batch at a time holds at most its own examples in flight.
    with FakeOpenAIServer(reply, delay_s=0.05) as server:
        distill(tmp_path / "one", server, batches_in_flight=1)
        assert server.max_in_flight <= PER_BATCH


def test_replicas_may_be_a_range_for_an_autoscaling_pool():
    conf = REPO_ROOT / "conf" / "distill.yaml"
    cfg = load_config(DistillConfig, conf, ["models.0.replicas=[1, 4]", "models.0.max_concurrent_batches=3"])
    pool = model_pool(cfg.models[0])
    compute = pool["compute"]
    assert (compute.min_size, compute.max_size, compute.initial_size) == (1, 4, 1)
    assert compute.max_concurrent_calls_per_actor == 3 and compute.max_tasks_in_flight_per_actor is None
    assert cfg.model_dump(mode="json")["models"][0]["replicas"] == [1, 4]  # config.yaml round-trips

    fixed = model_pool(ModelConfig(replicas=3, max_tasks_in_flight=1))["compute"]
    assert (fixed.min_size, fixed.max_size, fixed.max_tasks_in_flight_per_actor) == (3, 3, 1)
    for bad in ("[4, 1]", "0", "[1, 2, 3]", "many"):
        with pytest.raises(ConfigError, match="models.0.replicas'.*range \\[min, max\\]"):
            load_config(DistillConfig, conf, [f"models.0.replicas={bad}"])
