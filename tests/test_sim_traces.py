"""HAMSTER-style path traces: the format, drawing, step scoring and the ground-truth check."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from selfrevision.sim.block_plans import reference_plan
from selfrevision.sim.config import TraceSettings
from selfrevision.sim.scenes import build_cases
from selfrevision.sim.traces import (
    MASK_BLOCK,
    PathItem,
    Region,
    StepTarget,
    TraceParseError,
    draw_path,
    format_path,
    ground_truth_path,
    parse_path,
    parse_step,
    predict_block_paths,
    prepare_trace_steps,
    release_region,
    score_path,
    score_trace_steps,
)
from selfrevision.sim.world import BlockWorld
from tests.fixtures.sim import FIXTURES, CannedEngine, fast_config


def test_parser_reads_the_hamster_format():
    items = parse_path((FIXTURES / "hamster_answer.txt").read_text())
    assert [i.kind for i in items] == ["point", "point", "close", "point", "point", "point", "open", "point"]
    assert (items[0].x, items[0].y) == (0.52, 0.41) and (items[4].x, items[4].y) == (0.31, 0.5)
    assert parse_path(format_path(items)) == items
    loose = parse_path("Sure: [(.2,.3),<action>close gripper</action>,(0.4, 0.5), <action>Open Gripper</action>]")
    assert [i.kind for i in loose] == ["point", "close", "point", "open"]
    with pytest.raises(TraceParseError):
        parse_path("<ans>[<action>Close Gripper</action>]</ans>")


def test_step_kinds_follow_the_verb():
    assert parse_step("Move the red block to (.4,.1)") == StepTarget("pick_place", "red block", (0.4, 0.1))
    assert parse_step("Put the red block on the blue block") == StepTarget("pick_place", "red block", None,
                                                                           "blue block")
    assert parse_step("Pick up the green block").kind == "pick"
    assert parse_step("Push the blue block to (0.5, 0.2)").kind == "push"
    assert parse_step("Press the red block").kind == "touch"
    assert parse_step("Move to the table") is None  # no block: no trace


def test_drawn_trace_png(tmp_path):
    image = Image.new("RGB", (160, 120), (30, 30, 30))
    items = parse_path((FIXTURES / "hamster_answer.txt").read_text())
    drawn = draw_path(image, items)
    path = tmp_path / "trace.png"
    drawn.save(path)
    pixels = np.asarray(Image.open(path))
    assert (pixels != 30).any(axis=2).sum() > 200  # the line and markers were drawn
    grasp = pixels[int(0.62 * 120), int(0.53 * 160)]
    assert grasp[1] > 150 and grasp[0] < 100  # the green close-gripper dot


def test_ground_truth_paths_score_every_step(tmp_path):
    config = fast_config()
    cases = [c for c in build_cases(config) if c.case_id in ("blocks6_0/x", "blocks8_2/rainbow")]
    fraction = config.world.block_size_m / config.world.mat_size_m
    plans = [reference_plan(c, fraction) for c in cases]
    plans[0] = plans[0].replace("</plan>", "\nPick up the red block\nPress the blue block\n"
                                "Push the orange block to (0.5, 0.9)\nPut the red block on the blue block\n</plan>")
    steps = prepare_trace_steps(cases, plans, config, tmp_path, model="gt", method="sim")
    assert len(steps) >= 14 and all((tmp_path / s["image"]).is_file() for s in steps)
    records = score_trace_steps(steps, [s["ground_truth"] for s in steps], config, tmp_path)
    assert all(r["success"] for r in records), [r["check"]["reason"] for r in records if not r["success"]]
    assert {r["kind"] for r in records} == {"pick_place", "pick", "touch", "push"}
    assert all((tmp_path / r["image"]).is_file() for r in records)


def test_wrong_paths_fail_the_right_check(tmp_path):
    config = fast_config()
    with BlockWorld(config.world) as world:
        world.reset(build_cases(config)[0].blocks)  # blocks6_0: red block near (0.84, 0.12)
        target = StepTarget("pick_place", "red block", (0.3, 0.6))
        render = world.render(segmentation=True)
        mask = (render.segmentation == world.body_id("red block")).astype(np.uint8) * MASK_BLOCK
        truth = ground_truth_path(world, target)
        region = release_region(world, target)
        scene = (mask, region, world.camera, world.frame, TraceSettings())
    assert region == Region((0.3, 0.6), world.frame.block_top_z)
    assert score_path(truth, target, *scene).success
    wrong_object = [PathItem("point", 0.5, 0.9) if i == truth[2] else i for i in truth]
    check = score_path(wrong_object, target, *scene)
    assert not check.grasp_ok and check.release_ok and check.events_ok
    wrong_place = [PathItem("point", 0.9, 0.3) if i == truth[-3] else i for i in truth]
    assert not score_path(wrong_place, target, *scene).release_ok
    no_release = [i for i in truth if i.kind != "open"]
    check = score_path(no_release, target, *scene)
    assert not check.events_ok and not check.success


def test_paths_come_from_any_engine(tmp_path):
    config = fast_config()
    case = next(c for c in build_cases(config) if c.case_id == "blocks6_0/x")
    steps = prepare_trace_steps([case], [(FIXTURES / "x_plan_blocks6_0.txt").read_text()], config, tmp_path)
    answers = {s["text"]: s["ground_truth"] for s in steps}
    engine = CannedEngine(lambda prompt: next(a for t, a in answers.items() if f"<quest>{t}</quest>" in prompt))
    paths = predict_block_paths(engine, steps, tmp_path, config.traces)
    assert len(engine.requests) == len(steps) == 6
    part = engine.requests[0].messages[0]["content"][0]
    assert part["type"] == "image" and part["image"].size == (96, 72)
    records = score_trace_steps(steps, paths, config, tmp_path)
    assert [r["success"] for r in records] == [True] * 6
    garbage = score_trace_steps(steps[:1], ["I do not know"], config, tmp_path)[0]
    assert not garbage["success"] and not garbage["check"]["parsed"]


def test_trace_table_counts_scored_steps(tmp_path):
    from selfrevision.sim.report import write_trace_table

    def record(method, success, parsed=True):
        return {"model": "m", "method": method, "success": success,
                "check": {"parsed": parsed, "events_ok": success, "grasp_ok": success, "release_ok": parsed}}

    records = [record("p0", True), record("p0", False), record("p0", False, parsed=False), record("srv", True)]
    paths = write_trace_table(records, tmp_path)
    rows = paths["csv"].read_text().splitlines()
    assert rows[0].startswith("model,method,steps,successes,success_rate")
    assert rows[1].startswith("m,p0,3,1,0.3333,0.6667") and rows[2].startswith("m,srv,1,1,1.0")
    assert "| m | p0 | 3 | 0.33 |" in paths["markdown"].read_text()
