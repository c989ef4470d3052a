"""Outputs stay byte-compatible across refactors: a distill run and an evaluate run on the demo data
write the same shard columns (names and Arrow types, in order), the same ``results.json`` key paths
and the same files as the golden lists below, recorded from the code before issue 15's reshaping."""

from __future__ import annotations

import json

import pandas as pd
import pyarrow.parquet as pq
import pytest

from selfrevision.io import list_shards
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest
from tests.support.jobs import run_job_process
from tests.test_evaluate_judge import judge_reply

KEY_ENV = "SELFREVISION_TEST_JUDGE_KEY"
MODEL = "tiny-qwen2.5-vl"

# Recorded on the demo data before issue 15 reshaped the jobs (main at a61679b), with the run below.
SHARD_COLUMNS: list[tuple[str, str]] = [
    ("example_id", "string"),
    ("pair_id", "string"),
    ("model", "string"),
    ("strategy", "string"),
    ("image_path", "string"),
    ("image_bytes", "binary"),
    ("request", "string"),
    ("source", "string"),
    ("category", "string"),
    ("reference_plan", "string"),
    ("p0", "string"),
    ("final_plan", "string"),
    ("improved", "bool"),
    ("rounds", "int32"),
    ("n_calls", "int32"),
    ("prompt_tokens", "int64"),
    ("completion_tokens", "int64"),
    ("wall_time_s", "double"),
    ("engine_time_s", "double"),
    ("p0_parsed", "bool"),
    ("final_parsed", "bool"),
    ("flags", "string"),
    ("trace", "string"),
    ("error", "string"),
    ("node_id", "string"),
    ("finished_at", "double"),  # added (issue 25): each example's finish time, appended last
    ("engine_busy_s", "double"),  # added (issue 25): its share of the engine's busy time, appended last
]
JUDGMENT_COLUMNS: list[tuple[str, str]] = [
    ("dataset", "large_string"),
    ("group", "large_string"),
    ("label", "large_string"),
    ("target", "large_string"),
    ("baseline", "large_string"),
    ("key", "large_string"),
    ("image_path", "large_string"),
    ("request", "large_string"),
    ("target_plan", "large_string"),
    ("baseline_plan", "large_string"),
    ("identical", "bool"),
    ("Coverage", "large_string"),
    ("Ordering", "large_string"),
    ("Completeness", "large_string"),
    ("Image-Grounded", "large_string"),
    ("Overall", "large_string"),
    ("orders", "large_string"),
]
RESULTS_KEYS: list[str] = [
    "absolute",
    "absolute[].criteria",
    "absolute[].criteria.Completeness",
    "absolute[].criteria.Completeness.ci95",
    "absolute[].criteria.Completeness.mean",
    "absolute[].criteria.Completeness.n",
    "absolute[].criteria.Completeness.unparsed",
    "absolute[].criteria.Coverage",
    "absolute[].criteria.Coverage.ci95",
    "absolute[].criteria.Coverage.mean",
    "absolute[].criteria.Coverage.n",
    "absolute[].criteria.Coverage.unparsed",
    "absolute[].criteria.Image-Grounded",
    "absolute[].criteria.Image-Grounded.ci95",
    "absolute[].criteria.Image-Grounded.mean",
    "absolute[].criteria.Image-Grounded.n",
    "absolute[].criteria.Image-Grounded.unparsed",
    "absolute[].criteria.Ordering",
    "absolute[].criteria.Ordering.ci95",
    "absolute[].criteria.Ordering.mean",
    "absolute[].criteria.Ordering.n",
    "absolute[].criteria.Ordering.unparsed",
    "absolute[].criteria.Overall",
    "absolute[].criteria.Overall.ci95",
    "absolute[].criteria.Overall.mean",
    "absolute[].criteria.Overall.n",
    "absolute[].criteria.Overall.unparsed",
    "absolute[].dataset",
    "absolute[].group",
    "absolute[].label",
    "absolute[].source",
    "bootstrap",
    "bootstrap.confidence",
    "bootstrap.samples",
    "comparisons",
    "comparisons[].baseline",
    "comparisons[].criteria",
    "comparisons[].criteria.Completeness",
    "comparisons[].criteria.Completeness.baseline_win",
    "comparisons[].criteria.Completeness.baseline_win_ci95",
    "comparisons[].criteria.Completeness.errors",
    "comparisons[].criteria.Completeness.imp",
    "comparisons[].criteria.Completeness.imp_ci95",
    "comparisons[].criteria.Completeness.n",
    "comparisons[].criteria.Completeness.target_win",
    "comparisons[].criteria.Completeness.target_win_ci95",
    "comparisons[].criteria.Completeness.tie",
    "comparisons[].criteria.Completeness.tie_ci95",
    "comparisons[].criteria.Completeness.unparsed",
    "comparisons[].criteria.Coverage",
    "comparisons[].criteria.Coverage.baseline_win",
    "comparisons[].criteria.Coverage.baseline_win_ci95",
    "comparisons[].criteria.Coverage.errors",
    "comparisons[].criteria.Coverage.imp",
    "comparisons[].criteria.Coverage.imp_ci95",
    "comparisons[].criteria.Coverage.n",
    "comparisons[].criteria.Coverage.target_win",
    "comparisons[].criteria.Coverage.target_win_ci95",
    "comparisons[].criteria.Coverage.tie",
    "comparisons[].criteria.Coverage.tie_ci95",
    "comparisons[].criteria.Coverage.unparsed",
    "comparisons[].criteria.Image-Grounded",
    "comparisons[].criteria.Image-Grounded.baseline_win",
    "comparisons[].criteria.Image-Grounded.baseline_win_ci95",
    "comparisons[].criteria.Image-Grounded.errors",
    "comparisons[].criteria.Image-Grounded.imp",
    "comparisons[].criteria.Image-Grounded.imp_ci95",
    "comparisons[].criteria.Image-Grounded.n",
    "comparisons[].criteria.Image-Grounded.target_win",
    "comparisons[].criteria.Image-Grounded.target_win_ci95",
    "comparisons[].criteria.Image-Grounded.tie",
    "comparisons[].criteria.Image-Grounded.tie_ci95",
    "comparisons[].criteria.Image-Grounded.unparsed",
    "comparisons[].criteria.Ordering",
    "comparisons[].criteria.Ordering.baseline_win",
    "comparisons[].criteria.Ordering.baseline_win_ci95",
    "comparisons[].criteria.Ordering.errors",
    "comparisons[].criteria.Ordering.imp",
    "comparisons[].criteria.Ordering.imp_ci95",
    "comparisons[].criteria.Ordering.n",
    "comparisons[].criteria.Ordering.target_win",
    "comparisons[].criteria.Ordering.target_win_ci95",
    "comparisons[].criteria.Ordering.tie",
    "comparisons[].criteria.Ordering.tie_ci95",
    "comparisons[].criteria.Ordering.unparsed",
    "comparisons[].criteria.Overall",
    "comparisons[].criteria.Overall.baseline_win",
    "comparisons[].criteria.Overall.baseline_win_ci95",
    "comparisons[].criteria.Overall.errors",
    "comparisons[].criteria.Overall.imp",
    "comparisons[].criteria.Overall.imp_ci95",
    "comparisons[].criteria.Overall.n",
    "comparisons[].criteria.Overall.target_win",
    "comparisons[].criteria.Overall.target_win_ci95",
    "comparisons[].criteria.Overall.tie",
    "comparisons[].criteria.Overall.tie_ci95",
    "comparisons[].criteria.Overall.unparsed",
    "comparisons[].dataset",
    "comparisons[].extra_calls",
    "comparisons[].group",
    "comparisons[].identical",
    "comparisons[].label",
    "comparisons[].missing",
    "comparisons[].n",
    "comparisons[].target",
    "failed_policy",  # added with judge.failed (issue 22); an addition, no key changed
    "judge",
    "judge_engine",
    "orders",
    "prompt",
    "seed",
    "unparsed_policy",
]
EVALUATE_FILES: list[str] = [
    "absolute.csv",
    "absolute.md",
    "config.yaml",
    "imp.png",
    "judgments.parquet",
    "ratings.csv",
    "report.html",
    "results.csv",
    "results.json",
    "summary.json",
    "table1.md",
]
CSV_HEADERS: dict[str, list[str]] = {
    "absolute.csv": ["dataset", "group", "source", "label", "criterion", "n", "mean", "ci95", "unparsed"],
    "ratings.csv": [
        "item_id",
        "dataset",
        "group",
        "label",
        "target",
        "baseline",
        "Coverage",
        "Ordering",
        "Completeness",
        "Image-Grounded",
        "Overall",
        "rater",
    ],
    "results.csv": [
        "dataset",
        "group",
        "label",
        "target",
        "baseline",
        "examples",
        "identical",
        "missing",
        "extra_calls",
        "criterion",
        "n",
        "target_win",
        "baseline_win",
        "tie",
        "imp",
        "target_win_ci95_low",
        "target_win_ci95_high",
        "baseline_win_ci95_low",
        "baseline_win_ci95_high",
        "tie_ci95_low",
        "tie_ci95_high",
        "imp_ci95_low",
        "imp_ci95_high",
        "unparsed",
        "errors",
    ],
}


def key_paths(value, prefix: str = "") -> set[str]:
    """Every nested key path of a JSON value; list items share the path ``prefix[]``."""
    if isinstance(value, dict):
        paths = set()
        for key, sub in value.items():
            path = f"{prefix}.{key}" if prefix else key
            paths |= {path} | key_paths(sub, path)
        return paths
    if isinstance(value, list):
        return set().union(*(key_paths(item, f"{prefix}[]") for item in value)) if value else set()
    return set()


def responder(request: RecordedRequest) -> str:
    """The judge answers in the paper's JSON formats; anything else (none expected) gets a plan."""
    prompt = request.texts()[-1]
    if prompt.startswith("You will be given an image of a setting"):  # rubric
        return json.dumps({"Coverage": 4, "Ordering": 5, "Completeness": 3, "Image Grounded": 4, "Overall": 4})
    if prompt.startswith("You will be given a user input"):
        return judge_reply(prompt)
    return "<plan>1. Look around\n2. Pick it up</plan>"


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_distill_and_evaluate_outputs_keep_their_columns_keys_and_files(tmp_path, monkeypatch):
    distill = run_job_process(
        "distill",
        f"output_dir={tmp_path}",
        "run_name=d",
        "limit=3",
        "wandb.mode=disabled",
        "loop.max_tokens=8",
        "loop.verify.max_tokens=4",
        "models.0.num_cpus=0.5",
        "ray.task_num_cpus=0.1",
        timeout=360,
    )
    assert distill.returncode == 0, distill.stderr[-4000:]
    run = tmp_path / "d"
    [shard] = list_shards(str(run / MODEL / "shards"))
    schema = pq.read_schema(shard)
    columns = [(field.name, str(field.type)) for field in schema]

    monkeypatch.setenv(KEY_ENV, "sk-compat")
    with FakeOpenAIServer(responder=responder) as server:
        evaluate = run_job_process(
            "evaluate",
            f"input={run}",
            f"output_dir={tmp_path}",
            "run_name=e",
            "wandb.mode=disabled",
            "absolute=true",
            "chart=true",
            f"judge.model.openai.base_url={server.base_url}",
            f"judge.model.openai.api_key_env={KEY_ENV}",
            env={KEY_ENV: "sk-compat"},
            timeout=120,
        )
    assert evaluate.returncode == 0, evaluate.stderr[-4000:]
    out = tmp_path / "e"
    results = json.loads((out / "results.json").read_text())
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    headers = {name: list(pd.read_csv(out / name, nrows=0).columns) for name in files if name.endswith(".csv")}
    judgments = [(field.name, str(field.type)) for field in pq.read_schema(out / "judgments.parquet")]
    assert columns == SHARD_COLUMNS
    assert sorted(key_paths(results)) == RESULTS_KEYS
    assert judgments == JUDGMENT_COLUMNS
    assert files == EVALUATE_FILES
    assert headers == CSV_HEADERS
