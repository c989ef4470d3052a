"""``suite=traces`` end to end: real scene images the test draws, a hamster_eval.csv-style CSV with
the ``YOUR_PATH/`` placeholder, the planner, the HAMSTER path model and the VLM rater all behind a
scripted OpenAI-compatible server on 127.0.0.1 (real HTTP through the openai engine; the path model
answers in the HAMSTER server's list-of-parts message format, and some of its replies hold no path).
Then the sheet is filled in and the table recomputed from it alone."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from pipelines.evaluate_job import run_evaluation
from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.prompts import get_prompt
from selfrevision.runtime import run_job
from tests.fakes.openai_server import FakeOpenAIServer, RecordedRequest, chat_completion

BACKGROUND = (40, 90, 160)
P0 = ("<plan>1. Pick up the red cup and place it in the sink\n2. Push the drawer closed\n"
      "3. Press the light switch</plan>")
REVISED = ("<plan>1. Pick up the red cup and place it in the sink\n2. Push the drawer closed\n"
           "3. Press the light switch\n4. Put the sponge on the shelf</plan>")
PATH = ("<ans>[(0.10, 0.10), (0.50, 0.50), <action>Close Gripper</action>, (0.90, 0.90), "
        "<action>Open Gripper</action>]</ans>")


def hamster_reply(text: str) -> dict:
    """A HAMSTER server's chat completion: the message content is a list of parts."""
    body = chat_completion(None)
    body["choices"][0]["message"]["content"] = [{"type": "text", "text": text}]
    return body


def responder(request: RecordedRequest):
    prompt = request.texts()[-1]
    if prompt.startswith("You are writing instructions"):
        return P0
    if prompt.startswith("You are reviewing"):
        return "<critic>1. The sponge is left on the counter.</critic>"
    if prompt.startswith("You are revising"):
        return REVISED
    if prompt.startswith("You are comparing"):
        return "yes"
    if prompt.startswith("\nIn the image, please execute"):
        # a switch press gets no path at all: a failed step, not a crash
        return hamster_reply("I cannot find a switch." if "Press" in prompt else "Sure. " + PATH)
    if prompt.startswith("The picture shows a scene with a robot gripper"):
        return "Yes." if ("Pick up" in prompt or "Put the" in prompt) else "no, it misses the drawer"
    return (400, f"unexpected prompt {prompt[:60]!r}")


def make_scenes(root: Path, n: int = 3) -> Path:
    (root / "hamster_eval_images").mkdir(parents=True)
    rows = []
    for i in range(n):
        Image.new("RGB", (640, 480), (BACKGROUND[0] + 20 * i, *BACKGROUND[1:])).save(
            root / "hamster_eval_images" / f"scene{i}.jpg", quality=95)
        rows.append({"Scene": "kitchen", "User_Input": f"tidy the counter {i}",
                     "Image_Path": f"YOUR_PATH/hamster_eval_images/scene{i}.jpg"})
    pd.DataFrame(rows).to_csv(root / "hamster_eval.csv", index=False)
    return root / "hamster_eval.csv"


def fill(sheet: Path, filled: Path) -> None:
    """p0: step 1 correct, step 2 incorrect; SelfReVision: steps 1-2 correct, step 4 n/a in the
    first scene, correct in the second, unrated in the third. Press steps keep their automatic 0."""
    frame = pd.read_csv(sheet, dtype=str, keep_default_na=False)
    scenes = list(dict.fromkeys(frame["item_id"]))
    for i, row in frame.iterrows():
        if row["status"] != "ok":
            continue
        step, scene = int(row["step"]), scenes.index(row["item_id"])
        if row["method"] == "p0":
            frame.loc[i, "rating"] = "1" if step == 1 else "0"
        elif step in (1, 2):
            frame.loc[i, "rating"] = "yes" if step == 1 else "1"
        else:
            frame.loc[i, "rating"] = ["na", "1", ""][scene]
    frame.to_csv(filled, index=False)


@pytest.mark.timeout(120)
def test_traces_suite_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("SELFREVISION_TEST_TRACES_KEY", "fake-key")  # what HAMSTER's own client sends
    csv_path = make_scenes(tmp_path / "data")
    out = tmp_path / "out"
    with FakeOpenAIServer(responder=responder) as server:
        openai = f"{{base_url: '{server.base_url}', api_key_env: SELFREVISION_TEST_TRACES_KEY}}"
        argv = [
            f"output_dir={out}", "wandb.mode=disabled", "suite=traces", f"input={csv_path}",
            f"image_root={tmp_path / 'data'}", "traces.methods=[p0, crv]", "traces.image_max_side=320",
            f"traces.planner={{name: planner, path: planner-model, engine: openai, openai: {openai}}}",
            f"traces.path_model={{name: hamster, path: HAMSTER_dev, engine: openai, openai: {openai}}}",
            f"traces.rater={{name: vlm-rater, path: rater-model, engine: openai, openai: {openai}}}",
        ]
        assert run_job("evaluate", EvaluateConfig, run_evaluation, [*argv, "run_name=a"]) == 0
        calls = len(server.requests)
        # a rerun asks nothing again: plans, paths and verdicts all come from the cache
        assert run_job("evaluate", EvaluateConfig, run_evaluation, [*argv, "run_name=b"]) == 0
        assert len(server.requests) == calls
        # a generated plan source as a method: its plans are new calls, its (identical) steps' paths are not
        source = (f"sources={{gpt: {{kind: generate, label: GPT-4o, prompt: initial_plan@authors-hamster-v1, "
                  f"model: {{path: gpt-model, engine: openai, openai: {openai}}}}}}}")
        assert run_job("evaluate", EvaluateConfig, run_evaluation,
                       [*argv, source, "traces.methods=[p0, gpt]", "run_name=c"]) == 0
        assert [r.json["model"] for r in server.requests[calls:]] == ["gpt-model"] * 3
        generated = json.loads((out / "c" / "summary.json").read_text())["methods"]["gpt"]
        assert (generated["label"], generated["plans"], generated["steps"], generated["no_path"]) == ("GPT-4o", 3, 9, 3)

    requests = {kind: [r for r in server.requests[:calls] if r.json["model"] == kind]
                for kind in ("planner-model", "HAMSTER_dev", "rater-model")}
    # 3 scenes: p0 (1 call) and crv (p0, critique, revise, verify yes = 4 calls); p0 plans are asked twice
    assert len(requests["planner-model"]) == 3 * (1 + 4)
    expected = get_prompt("initial_plan@authors-hamster-v1").render(user_input="tidy the counter 0")
    first = next(r for r in requests["planner-model"] if r.texts()[-1] == expected)
    assert len(first.images()) == 1
    # one path per step: 3 steps of p0 + 4 of SelfReVision per scene, identical steps asked once
    assert len(requests["HAMSTER_dev"]) == 3 * 4
    steps = ["Pick up the red cup and place it in the sink", "Push the drawer closed", "Press the light switch",
             "Put the sponge on the shelf"]
    asked = sorted(r.texts()[-1] for r in requests["HAMSTER_dev"])
    assert asked == sorted(get_prompt("hamster_path").render(quest=s) for s in steps for _ in range(3))
    assert requests["HAMSTER_dev"][0].images()[0][1].size == (640, 480)
    # drawn paths only, each (image, step) once: steps 1, 2 and 4 per scene
    assert len(requests["rater-model"]) == 3 * 3

    run = out / "a"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "ok", summary
    assert summary["scenes"] == 3
    assert summary["methods"]["p0"] == {"label": "p0", "plans": 3, "plan_errors": 0, "extra_calls": 0.0,
                                        "steps": 9, "paths": 6, "no_path": 3, "engine_errors": 0}
    assert summary["methods"]["crv"]["label"] == "SelfReVision"
    assert summary["methods"]["crv"]["extra_calls"] == 3.0  # critique, revise, verify
    assert summary["methods"]["crv"]["steps"] == 12 and summary["methods"]["crv"]["no_path"] == 3

    sheet = pd.read_csv(run / "ratings.csv", dtype=str, keep_default_na=False)
    assert list(sheet.columns[:4]) == ["item_id", "method", "step", "rating"]
    assert len(sheet) == 21
    failed = sheet[sheet["status"] == "no_path"]
    assert len(failed) == 6 and set(failed["rating"]) == {"0"} and set(failed["image"]) == {""}
    assert set(failed["text"]) == {"Press the light switch"}
    drawn = sheet[sheet["status"] == "ok"]
    assert set(drawn["rating"]) == {""}
    for image in drawn["image"]:
        pixels = np.asarray(Image.open(run / image).convert("RGB"))
        assert pixels.shape == (240, 320, 3)
        # the path runs along the diagonal: drawn there, the background untouched elsewhere
        assert np.abs(pixels[5, 310, 1:].astype(int) - BACKGROUND[1:]).max() < 12
        assert np.abs(pixels[60, 80].astype(int) - pixels[5, 310].astype(int)).sum() > 60

    page = (run / "rating_sheet.html").read_text()
    assert page.count("<img ") == len(drawn) and page.count("type='radio'") == 3 * len(drawn)
    assert "Plan 1" in page and "Plan 2" in page and "SelfReVision" not in page  # blinded
    assert page.count("counted as incorrect") == 6

    rater = pd.read_csv(run / "rater_ratings.csv", dtype=str, keep_default_na=False)
    assert dict(zip(rater["text"], rater["rating"])) == {
        "Pick up the red cup and place it in the sink": "1", "Push the drawer closed": "0",
        "Press the light switch": "0", "Put the sponge on the shelf": "1"}
    rater_table = {r["method"]: r for r in csv.DictReader((run / "rater_table.csv").open())}
    assert float(rater_table["p0"]["success_rate"]) == pytest.approx(3 / 9, abs=1e-4)
    assert float(rater_table["crv"]["success_rate"]) == pytest.approx(6 / 12, abs=1e-4)

    # the filled sheet alone gives the table: no server is running any more
    filled = tmp_path / "filled.csv"
    fill(run / "ratings.csv", filled)
    argv = [f"output_dir={out}", "wandb.mode=disabled", "suite=traces", "run_name=table",
            f"traces.ratings={filled}", f"traces.rater_ratings=[{run}]"]
    assert run_job("evaluate", EvaluateConfig, run_evaluation, argv) == 0
    table = {r["method"]: r for r in csv.DictReader((out / "table" / "trace_table.csv").open())}
    assert (table["p0"]["correct"], table["p0"]["incorrect"], table["p0"]["unrated"]) == ("3", "6", "0")
    assert float(table["p0"]["success_rate"]) == pytest.approx(3 / 9, abs=1e-4)
    crv = table["crv"]
    assert (crv["label"], crv["correct"], crv["incorrect"], crv["not_applicable"], crv["unrated"]) == (
        "SelfReVision", "7", "3", "1", "1")
    assert float(crv["success_rate"]) == pytest.approx(0.7)
    assert "| SelfReVision | 12 | 7 | 3 | 1 | 1 | 70% |" in (out / "table" / "trace_table.md").read_text()
    # agreement with the VLM rater on the 19 steps both rated: it calls every push wrong (3 disagreements)
    report = json.loads((out / "table" / "agreement.json").read_text())["a"]
    assert report["items"] == 19
    assert report["observed"] == pytest.approx(16 / 19)
    assert report["bp"] == pytest.approx(2 * 16 / 19 - 1)


@pytest.mark.timeout(30)
def test_bad_ratings_and_methods_are_config_errors(tmp_path, capsys):
    filled = tmp_path / "filled.csv"
    filled.write_text("item_id,method,step,rating\nabc,p0,1,maybe\n")
    argv = [f"output_dir={tmp_path / 'out'}", "wandb.mode=disabled", "suite=traces"]
    assert run_job("evaluate", EvaluateConfig, run_evaluation, [*argv, f"traces.ratings={filled}"]) == 2
    error = capsys.readouterr().err
    assert "traces.ratings" in error and "'maybe'" in error
    scenes = make_scenes(tmp_path / "data")
    assert run_job("evaluate", EvaluateConfig, run_evaluation, [
        *argv, f"input={scenes}", f"image_root={tmp_path / 'data'}", "traces.methods=[nonsense]"]) == 2
    assert "traces.methods: 'nonsense' is neither a distill strategy" in capsys.readouterr().err


def test_hamster_prompts_are_the_authors():
    """The action-restricted prompts as main_hamster.py builds them (spot checks of the exact text)."""
    plan = get_prompt("initial_plan@authors-hamster-v1").render(user_input="make tea")
    assert plan.endswith("nested bullet points\n\nUser Input: make tea")
    assert ('0. Only actions to use for plans: "move", "place", "pick up and place", "pick up and put", "put", '
            '"hit", "push", "press"\n') in plan
    assert "specific to this setting. \n\nFollow these rules:\n" in plan
    assert 'ends with "</plan>". \nNo other text' in plan
    critique = get_prompt("critique@authors-hamster-v1").render(user_input="u", current_plan="p")
    assert critique.endswith("diagnosing problems.\n\nUser Input: u\nCurrent Plan: p")
    verify = get_prompt("verify@authors-hamster-v1").render(user_input="u", initial_plan="a", revised_plan="b")
    assert verify.startswith("You are comparing two sets of plans") and verify.endswith("\nPlan 1: a\nPlan 2: b")
    path = get_prompt("hamster_path").render(quest="open the drawer")
    assert path.startswith("\nIn the image, please execute the command described in <quest>open the drawer</quest>.\n")


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_paper_preset_runs_on_the_tiny_model(tmp_path, monkeypatch, tiny_qwen_path):
    """conf/paper/traces.yaml at limit=2 with a real (tiny, random-weight) planner and the scripted
    HAMSTER server: crv_reference in early-stop mode with reference parsing, the authors' prompts."""
    monkeypatch.setenv("SELFREVISION_TEST_TRACES_KEY", "fake-key")
    csv_path = make_scenes(tmp_path / "data")
    out = tmp_path / "out"
    with FakeOpenAIServer(responder=lambda request: hamster_reply(PATH)) as server:
        argv = [
            "config=conf/paper/traces.yaml", f"output_dir={out}", "run_name=paper", "wandb.mode=disabled",
            f"input={csv_path}", f"image_root={tmp_path / 'data'}", "limit=2",
            f"traces.planner={{name: tiny, path: '{tiny_qwen_path}', engine: transformers}}",
            "traces.loop.max_tokens=24", "traces.loop.max_rounds=2",
            f"traces.path_model.openai={{base_url: '{server.base_url}', api_key_env: SELFREVISION_TEST_TRACES_KEY}}",
        ]
        assert run_job("evaluate", EvaluateConfig, run_evaluation, argv) == 0
    summary = json.loads((out / "paper" / "summary.json").read_text())
    assert summary["scenes"] == 2
    assert {m: v["plans"] for m, v in summary["methods"].items()} == {"p0": 2, "crv_reference": 2}
    assert summary["methods"]["crv_reference"]["label"] == "SelfReVision (reference)"
    sheet = pd.read_csv(out / "paper" / "ratings.csv", dtype=str, keep_default_na=False)
    assert set(sheet["method"]) <= {"p0", "crv_reference"}
    assert all((out / "paper" / image).is_file() for image in sheet["image"] if image)


@pytest.mark.timeout(30)
def test_the_sheets_four_column_export_makes_the_table(tmp_path):
    """What rating_sheet.html saves (item_id, method, step, rating only) is a valid filled sheet."""
    filled = tmp_path / "ratings.csv"
    filled.write_text('"item_id","method","step","rating"\n"a","crv","1","1"\n"a","crv","2","0"\n'
                      '"a","crv","3","na"\n"a","p0","1","na"\n"a","p0","2",""\n')
    argv = [f"output_dir={tmp_path / 'out'}", "run_name=t", "wandb.mode=disabled", "suite=traces",
            f"traces.ratings={filled}"]
    assert run_job("evaluate", EvaluateConfig, run_evaluation, argv) == 0
    table = (tmp_path / "out" / "t" / "trace_table.md").read_text()
    assert "| SelfReVision | 3 | 1 | 1 | 1 | 0 | 50% |" in table
    assert "| p0 | 2 | 0 | 0 | 1 | 1 | – |" in table
    summary = json.loads((tmp_path / "out" / "t" / "summary.json").read_text())
    assert summary["success_rate"] == {"SelfReVision": 0.5, "p0": None}
