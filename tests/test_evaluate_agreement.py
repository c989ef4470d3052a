"""Rater agreement: Brennan-Prediger, Cohen's kappa and full consensus against hand-computed values,
the rater CSV format, and ``suite=agreement`` end to end."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from pipelines.evaluate_job import run_evaluation
from selfrevision.errors import ConfigError
from selfrevision.evaluate.agreement import agreement_report, load_raters
from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.evaluate.judge import CRITERIA
from selfrevision.runtime import run_job
from selfrevision.stats import brennan_prediger, cohen_kappa, full_consensus

X = dict(enumerate(["A", "A", "B", "Tie", "A", "B"]))
Y = dict(enumerate(["A", "B", "B", "Tie", "B", "A"]))


def test_brennan_prediger_with_three_categories_by_hand():
    # agree on items 0, 2, 3: p_o = 1/2, BP = (1/2 - 1/3) / (1 - 1/3) = 1/4
    assert brennan_prediger(X, Y, categories=3) == pytest.approx(0.25)
    assert brennan_prediger(X, X, categories=3) == pytest.approx(1.0)
    # never agreeing is below chance: (0 - 1/3) / (2/3) = -1/2
    assert brennan_prediger({0: "A", 1: "B"}, {0: "B", 1: "A"}) == pytest.approx(-0.5)
    # two categories: chance is 1/2, so p_o = 1/2 gives 0
    assert brennan_prediger(X, Y, categories=2) == pytest.approx(0.0)


def test_cohen_kappa_by_hand():
    # X: A 3/6, B 2/6, Tie 1/6; Y: A 2/6, B 3/6, Tie 1/6 -> p_e = (6 + 6 + 1) / 36 = 13/36
    # kappa = (1/2 - 13/36) / (1 - 13/36) = 5/23
    assert cohen_kappa(X, Y) == pytest.approx(5 / 23)
    assert cohen_kappa({0: "A", 1: "A"}, {0: "A", 1: "A"}) is None  # p_e = 1: undefined
    assert cohen_kappa({0: "A"}, {1: "A"}) is None  # nothing rated by both
    # only commonly rated items count
    assert cohen_kappa({**X, 9: "A"}, {**Y, 8: "B"}) == pytest.approx(5 / 23)


def test_full_consensus_counts_items_every_rater_rated():
    share, items = full_consensus([X, Y, X])
    assert (share, items) == (0.5, 6)  # items 0, 2, 3
    assert full_consensus([{0: "A", 1: "B"}, {0: "A"}]) == (1.0, 1)


def write_raters(path, rows, plan_a=None):
    frame = pd.DataFrame(rows, columns=["item_id", "rater", *CRITERIA])
    if plan_a is not None:
        frame["plan_a"] = plan_a
    frame.to_csv(path, index=False)
    return str(path)


def test_plan_a_column_maps_positions_to_sides_so_swapped_raters_agree(tmp_path):
    # alice saw the target as Plan A, bob saw it as Plan B: "A" from alice means what "B" from bob means
    alice = write_raters(
        tmp_path / "alice.csv", [["i1", "alice", "A", "A", "Tie", "A", "A"]], plan_a=["target"]
    )
    bob = write_raters(
        tmp_path / "bob.csv", [["i1", "bob", "Plan B", "b", "tie", "B", "B"]], plan_a=["baseline"]
    )
    raters = load_raters(alice, "human") + load_raters(bob, "human")
    assert raters[0].labels["Overall"] == {"i1": "target"} == raters[1].labels["Overall"]
    report = agreement_report(raters)
    assert report["criteria"]["Overall"]["pair_types"]["human-human"]["bp"] == 1.0


def test_bare_positions_cannot_be_compared_with_sides(tmp_path):
    sides = write_raters(tmp_path / "s.csv", [["i1", "s", "target", "tie", "tie", "tie", "baseline"]])
    bare = write_raters(tmp_path / "b.csv", [["i1", "b", "A", "A", "A", "A", "A"]])
    with pytest.raises(ConfigError, match="plan_a"):
        agreement_report(load_raters(sides, "human") + load_raters(bare, "model"))
    junk = write_raters(tmp_path / "j.csv", [["i1", "j", "maybe", "A", "A", "A", "A"]])
    with pytest.raises(ConfigError, match="cannot read Coverage"):
        load_raters(junk, "human")


def test_agreement_suite_on_humans_and_judge_runs(tmp_path):
    labels = {
        "h1": ["A", "A", "B", "Tie", "A", "B"],
        "h2": ["A", "B", "B", "Tie", "B", "A"],
        "h3": ["A", "A", "B", "Tie", "A", "B"],
    }
    humans = tmp_path / "humans.csv"  # three annotators in one file, target always shown as Plan A
    write_raters(
        humans,
        [[f"item{i}", name, *[lab] * 5] for name, labs in labels.items() for i, lab in enumerate(labs)],
        plan_a=["target"] * 18,
    )
    side = {"A": "target", "B": "baseline", "Tie": "tie"}
    runs = []
    for run, labs in (
        ("judge-r0", labels["h1"]),
        ("judge-r1", labels["h1"]),
    ):  # two judge runs, as ratings.csv
        folder = tmp_path / run
        folder.mkdir()
        rows = [
            {
                "item_id": f"item{i}",
                "rater": "gpt",
                "dataset": "places",
                "group": "m",
                "label": "SelfReVision",
                "target": "m:final_plan",
                "baseline": "m:p0",
                **dict.fromkeys(CRITERIA, side[lab]),
            }
            for i, lab in enumerate(labs)
        ]
        pd.DataFrame(rows).to_csv(folder / "ratings.csv", index=False)
        runs.append(str(folder))
    argv = [
        "suite=agreement",
        f"output_dir={tmp_path / 'out'}",
        "run_name=agree",
        "wandb.mode=disabled",
        f"agreement.human=[{humans}]",
        f"agreement.model=[{runs[0]},{runs[1]}]",
    ]
    assert run_job("evaluate", EvaluateConfig, run_evaluation, argv) == 0
    report = json.loads((tmp_path / "out" / "agree" / "agreement.json").read_text())
    overall = report["criteria"]["Overall"]
    # human pairs: h1-h2 1/4, h1-h3 1, h2-h3 1/4 -> mean 1/2
    assert overall["pair_types"]["human-human"]["bp"] == pytest.approx(0.5)
    assert overall["pair_types"]["model-model"]["bp"] == pytest.approx(1.0)
    # human-model: each run equals h1 and h3 (1) and differs from h2 like h1 does (1/4): (4 * 1 + 2 * 1/4) / 6
    assert overall["pair_types"]["human-model"]["bp"] == pytest.approx(0.75)
    assert overall["pair_types"]["human-model"]["pairs"] == 6
    assert overall["pair_types"]["human-human"]["kappa"] == pytest.approx((5 / 23 + 1 + 5 / 23) / 3, abs=1e-4)
    assert overall["full_consensus"]["human"] == {"share": 0.5, "items": 6, "raters": 3}
    table = (tmp_path / "out" / "agree" / "agreement.md").read_text()
    assert "| Overall | 0.500 | 1.000 | 0.750 |" in table
