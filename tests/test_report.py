"""report.html for every job kind, opened in headless Chromium (Debian's package, driven over the
DevTools protocol on a pipe): no console errors, the filters change which cards show, a
screenshot per report. Run dirs are real outputs made the cheap way: distill shards with traces
from the real loop on a scripted engine, written in the shard schema; an evaluate run of the real
job against the fake judge server (its report comes from ``run_job``'s hook); embodied cases run
in the real block world; prepare and train folders in the layouts those jobs write. Plus: a 10K-row
distill report within a memory bound, and a rebuild from an object store.

``SELFREVISION_REPORT_SCREENSHOTS=docs/reports`` also writes each screenshot, downscaled, there
(how docs/reports.md's pictures are made).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shlex
import shutil
import subprocess
import tracemalloc
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs
import pytest
from PIL import Image

from pipelines.evaluate_job import run_evaluation
from selfrevision.distill import LoopConfig, LoopExample, run_examples
from selfrevision.distill.records import SHARD_SCHEMA
from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.io import ShardWriter, write_json_atomic, write_text_atomic
from selfrevision.prepare.records import DECISION_SCHEMA, PAIR_SCHEMA
from selfrevision.report import page, write_report
from selfrevision.report.__main__ import main as report_main
from selfrevision.runtime import run_job, write_run_report
from tests.fakes.openai_server import FakeOpenAIServer
from tests.fakes.scripted_engine import ScriptedEngine
from tests.test_evaluate_job import KEY, KEY_ENV, make_distill_run, responder

CHROMIUM = shutil.which("chromium")
needs_chromium = pytest.mark.skipif(CHROMIUM is None,
                                    reason="no chromium on PATH: run infra/setup-test-deps.sh (make test does)")
SCREENSHOTS = os.environ.get("SELFREVISION_REPORT_SCREENSHOTS")


class Browser:
    """Headless Chromium over ``--remote-debugging-pipe``: commands on fd 3, replies on fd 4,
    each a JSON message ending in NUL. Collects console errors and uncaught exceptions."""

    def __init__(self, profile: Path):
        self._to_child_r, self._to_child_w = os.pipe()
        self._from_child_r, self._from_child_w = os.pipe()
        flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={profile}", "--remote-debugging-pipe", "--hide-scrollbars"]
        command = f"{shlex.join([CHROMIUM, *flags, 'about:blank'])} 3<&{self._to_child_r} 4>&{self._from_child_w}"
        self.proc = subprocess.Popen(["bash", "-c", f"exec {command}"],
                                     pass_fds=(self._to_child_r, self._from_child_w),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(self._to_child_r)
        os.close(self._from_child_w)
        self._reader = os.fdopen(self._from_child_r, "rb")
        self._buffer = b""
        self._id = 0
        self.errors: list[str] = []
        self.session: str | None = None

    def _read_message(self) -> dict:
        while b"\0" not in self._buffer:
            chunk = os.read(self._reader.fileno(), 1 << 16)
            if not chunk:
                raise RuntimeError("chromium closed its DevTools pipe")
            self._buffer += chunk
        message, _, self._buffer = self._buffer.partition(b"\0")
        return json.loads(message)

    def _note(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            self.errors.append(details.get("exception", {}).get("description") or details.get("text"))
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append(" ".join(str(a.get("value", a.get("description"))) for a in params.get("args", [])))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            self.errors.append(params["entry"].get("text"))

    def send(self, method: str, params: dict | None = None, session: bool = True) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session:
            message["sessionId"] = self.session
        os.write(self._to_child_w, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._read_message()
            self._note(reply)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def wait_for(self, event: str) -> None:
        while True:
            message = self._read_message()
            self._note(message)
            if message.get("method") == event:
                return

    def open(self, path: Path) -> None:
        target = self.send("Target.createTarget", {"url": "about:blank"}, session=False)["targetId"]
        self.session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True},
                                 session=False)["sessionId"]
        for domain in ("Runtime", "Log", "Page"):
            self.send(f"{domain}.enable")
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": False})
        self.send("Page.navigate", {"url": path.resolve().as_uri()})
        self.wait_for("Page.loadEventFired")

    def js(self, expression: str):
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        if "exceptionDetails" in result:
            raise RuntimeError(result["exceptionDetails"])
        return result["result"].get("value")

    def screenshot(self, path: Path) -> bytes:
        data = base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"})["data"])
        path.write_bytes(data)
        return data

    def close(self) -> None:
        try:
            self.send("Browser.close", session=False)
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_child_w)
        self._reader.close()


@pytest.fixture
def browser(tmp_path):
    b = Browser(tmp_path / "chromium-profile")
    try:
        yield b
    finally:
        b.close()


def visible_cards(b: Browser) -> list[dict]:
    return b.js("Array.from(document.querySelectorAll('.card')).filter(c => c.offsetParent !== null)"
                ".map(c => Object.assign({}, c.dataset))")


def choose(b: Browser, key: str, value: str) -> None:
    """Pick ``value`` in the filter ``key`` (an error when the select or the option is missing)."""
    b.js(f"(() => {{ const s = document.getElementById('filter-{key}'); s.value = {json.dumps(value)};"
         f"if (s.value !== {json.dumps(value)}) throw new Error('no option ' + {json.dumps(value)});"
         "s.dispatchEvent(new Event('change')); })()")


def report_of(run: Path) -> str:
    """Write the run's report.html and return it."""
    write_report(str(run))
    return (run / "report.html").read_text()


def shoot(b: Browser, tmp_path: Path, name: str) -> None:
    """A screenshot under the test's tmp dir (and, downscaled, under SCREENSHOTS when set)."""
    shot = b.screenshot(tmp_path / f"{name}.png")
    assert Image.open(io.BytesIO(shot)).size == (1280, 900)
    if SCREENSHOTS:
        image = Image.open(io.BytesIO(shot)).convert("RGB").resize((960, 675), Image.LANCZOS)
        target = Path(SCREENSHOTS) / f"{name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        image.quantize(colors=96).save(target, optimize=True)


def check_page(b: Browser, report: Path, tmp_path: Path, name: str) -> int:
    """Open the report: no console errors, every card shown at first, a screenshot; returns the cards."""
    html = report.read_text()
    assert "http://" not in html.replace('xmlns="http://www.w3.org/2000/svg"', "")
    assert "https://" not in html  # self-contained: nothing to fetch
    b.open(report)
    total = b.js("document.querySelectorAll('.card').length")
    assert b.js("document.getElementById('shown').textContent") == f"{total} of {total} cards shown"
    shoot(b, tmp_path, name)
    assert b.errors == []
    return total


@needs_chromium
@pytest.mark.timeout(60)
def test_the_browser_checks_can_fail(tmp_path, browser):
    """The checks every report test relies on catch what they look for: a thrown error and a
    console error are collected, a filter value the page does not offer is an error."""
    page_file = tmp_path / "broken.html"
    page_file.write_text(page.render_page("broken", "", [page.filter_bar([{"kind": "a"}])])
                         .replace("</body>", "<script>console.error('logged'); null.boom;</script></body>"))
    browser.open(page_file)
    assert any("logged" in e for e in browser.errors) and any("TypeError" in e for e in browser.errors)
    choose(browser, "kind", "a")
    with pytest.raises(RuntimeError, match="no option b"):
        choose(browser, "kind", "b")
    with pytest.raises(RuntimeError):
        choose(browser, "other", "a")


def test_the_reports_read_columns_the_jobs_write():
    """A report reads the columns it names that a shard has (older runs lack some), so a column
    renamed in a job's schema would vanish from its report silently; this keeps the names in step."""
    from selfrevision.distill.records import shard_columns
    from selfrevision.evaluate.records import judgment_columns
    from selfrevision.report import prepare

    assert set(prepare.DECISION_COLUMNS) <= set(DECISION_SCHEMA.names)
    assert set(prepare.REQUEST_COLUMNS) <= set(PAIR_SCHEMA.names)
    # The distill and evaluate reports name their columns through these, which refuse a name the
    # job's schema lacks when the report module is imported.
    for columns in (shard_columns, judgment_columns):
        with pytest.raises(KeyError):
            columns("no_such_column")


# --- distill ---------------------------------------------------------------------------------

P0 = "1. Walk to the table\n2. Pick up the cup"


def scripted_crv() -> ScriptedEngine:
    """Task 0 fails at the engine; tasks 2 and 4 win at their second revision, the others never."""
    revisions: dict[int, int] = {}

    def task(call) -> int:
        return int(call.prompt.split("task ", 1)[1][0])

    def initial(call):
        return ScriptedEngine.error("boom") if task(call) == 0 else f"<plan>{P0}</plan>"

    def revise(call):
        revisions[task(call)] = revisions.get(task(call), 0) + 1
        return f"<plan>{P0} careful rev{revisions[task(call)]}</plan>"

    def verify(call):
        return "Yes." if task(call) in (2, 4) and "careful rev2" in call.prompt else "No"

    return ScriptedEngine({"initial_plan": initial, "critique": "<critic>1. Too vague about the cup</critic>",
                           "revise": revise, "verify": verify})


def make_distill_dir(root: Path, n: int = 6) -> Path:
    (root / "images").mkdir(parents=True)
    examples, paths = [], {}
    for i in range(n):
        path = root / "images" / f"scene{i}.png"
        Image.new("RGB", (96, 64), (40 * i, 120, 200 - 30 * i)).save(path)
        paths[f"ex{i}"] = str(path)
        examples.append(LoopExample(f"ex{i}", Image.open(path).convert("RGB"), f"Bring me the cup, task {i}"))
    loop = LoopConfig(strategy="crv", max_rounds=2, revisions_per_round=2)
    rows = []
    for result in run_examples(scripted_crv(), examples, loop):
        row = result.to_row()
        row.update(model="tiny-a", image_path=paths[result.example_id], node_id="node-1")
        rows.append({f.name: row.get(f.name) for f in SHARD_SCHEMA})
    rows.append({**{f.name: None for f in SHARD_SCHEMA}, "example_id": "missing", "model": "tiny-a",
                 "image_path": str(root / "gone.png"), "request": "Wipe the table", "improved": False,
                 "rounds": 0, "n_calls": 0, "trace": "[]", "error": "image_missing: gone.png"})
    writer = ShardWriter(str(root / "tiny-a" / "shards"), schema=SHARD_SCHEMA)
    writer.write(pa.Table.from_pylist(rows[:4], schema=SHARD_SCHEMA))
    writer.write(pa.Table.from_pylist(rows[4:], schema=SHARD_SCHEMA))
    write_json_atomic(root / "tiny-a" / "summary.json", {"input": n + 1, "done": n + 1, "strategy": "crv"})
    write_json_atomic(root / "summary.json", {"job": "distill", "status": "ok", "input": n + 1, "wall_time_s": 3.2})
    return root


@needs_chromium
@pytest.mark.timeout(120)
def test_distill_report_shows_attempts_and_its_filters_pick_cards(tmp_path, browser):
    run = make_distill_dir(tmp_path / "distill")
    assert report_main([str(run)]) == 0
    report = run / "report.html"
    html = report.read_text()
    assert "data:image/jpeg;base64," in html  # thumbnails inline
    assert "<ins>careful rev2</ins>" in html  # the word diff of an improved plan against p0
    assert "round 1 · attempt 2" in html and "accepted" in html and "rejected" in html
    assert "Too vague about the cup" in html  # the critique
    total = check_page(browser, report, tmp_path, "distill")
    assert total == 7
    choose(browser, "outcome", "improved")
    improved = visible_cards(browser)
    assert [c["outcome"] for c in improved] == ["improved"] * 2  # tasks 2 and 4
    assert browser.js("document.getElementById('shown').textContent") == "2 of 7 cards shown"
    choose(browser, "outcome", "all")
    choose(browser, "reason", "engine-error-at-initial_plan")
    assert [c["outcome"] for c in visible_cards(browser)] == ["error"]
    choose(browser, "reason", "image_missing")
    assert [c["reason"] for c in visible_cards(browser)] == ["image_missing"]
    assert browser.errors == []


def _trace(i: int) -> str:
    steps = [{"index": k, "stage": stage, "kind": "generate", "round": 1 + k // 4, "attempt": 1 + k % 2,
              "output": f"<plan>1. step {i}-{k} " + "words " * 60 + "</plan>", "prompt_tokens": 300,
              "completion_tokens": 60, "verdict": (k % 4 == 3) if stage == "verify" else None}
             for k, stage in enumerate(["critique", "revise", "verify", "verify"] * 3)]
    return json.dumps([{"index": -1, "stage": "initial_plan", "kind": "generate", "output": P0}, *steps])


@pytest.mark.timeout(180)
def test_a_10k_row_distill_report_streams_within_a_memory_bound(tmp_path):
    """10,000 rows in 100 shards, ~4.5 KB of trace each (45 MB in all). Loading every trace as a
    string alone would take those 45 MB (parsed, several times more); the report holds one shard
    and the bounded card sample, so its peak Python allocation (tracemalloc) and its peak Arrow
    allocation (the shards as read, which tracemalloc does not see) must each stay under 12 MB."""
    root = tmp_path / "big"
    image = root / "scene.png"
    image.parent.mkdir(parents=True)
    Image.new("RGB", (320, 240), (90, 140, 60)).save(image)
    writer = ShardWriter(str(root / "m" / "shards"), schema=SHARD_SCHEMA)
    trace_bytes = 0
    for shard in range(100):
        rows = []
        for i in range(shard * 100, shard * 100 + 100):
            trace = _trace(i)
            trace_bytes += len(trace)
            rows.append({"example_id": f"e{i:05d}", "model": "m", "strategy": "crv", "image_path": str(image),
                         "request": f"task {i}", "p0": P0, "final_plan": P0 + f"\n3. done {i}",
                         "improved": i % 3 == 0, "rounds": 1 + i % 5, "n_calls": 13, "prompt_tokens": 3600,
                         "completion_tokens": 720, "wall_time_s": 2.0, "engine_time_s": 1.8, "trace": trace,
                         "error": "engine error at critique" if i % 50 == 0 else None})
        writer.write(pa.Table.from_pylist(rows, schema=SHARD_SCHEMA))
    write_json_atomic(root / "summary.json", {"job": "distill", "status": "ok", "input": 10_000})
    assert trace_bytes > 40e6
    default_pool = pa.default_memory_pool()
    arrow = pa.proxy_memory_pool(default_pool)  # counts what is allocated through it while it is the default
    pa.set_memory_pool(arrow)
    tracemalloc.start()
    try:
        write_report(str(root), cards_per_group=20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        pa.set_memory_pool(default_pool)
    assert peak < 12e6, f"peak {peak / 1e6:.1f} MB"
    assert 0 < arrow.max_memory() < 12e6, f"Arrow peak {arrow.max_memory() / 1e6:.1f} MB"
    assert arrow.bytes_allocated() == 0  # nothing read through it outlives the report
    html = (root / "report.html").read_text()
    assert html.count('<div class="card"') == 3 * 20  # improved, not improved, error: 20 each
    assert "10,000 examples" in html


@pytest.mark.timeout(120)
def test_a_report_rebuilds_from_an_object_store_run_dir(tmp_path, monkeypatch):
    from tests.support.object_store import s3_endpoint

    run = make_distill_dir(tmp_path / "distill")
    with s3_endpoint("runs") as env:
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        s3 = pafs.S3FileSystem(endpoint_override=env["AWS_ENDPOINT_URL"], access_key="testing",
                               secret_key="testing", region="us-east-1")
        pafs.copy_files(str(run), "runs/distill", source_filesystem=pafs.LocalFileSystem(),
                        destination_filesystem=s3)
        assert report_main(["s3://runs/distill"]) == 0
        with s3.open_input_stream("runs/distill/report.html") as handle:
            html = handle.read().decode()
    assert "Model tiny-a: 7 examples" in html and html.count('<div class="card"') == 7


def test_not_a_run_dir_is_a_clear_error_and_a_failing_report_never_fails_the_job(tmp_path, capsys, caplog):
    assert report_main([str(tmp_path / "nowhere")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    write_run_report("distill", str(tmp_path / "empty"))  # logs, never raises
    assert "report.html not written" in caplog.text and not (tmp_path / "empty" / "report.html").exists()


# --- prepare ---------------------------------------------------------------------------------

def make_prepare_dir(root: Path) -> Path:
    """decisions/ and pairs/ shards in the prepare job's schemas (kept, filtered, error rows)."""
    (root / "images").mkdir(parents=True)
    decisions, pairs = [], []
    spec = [("kept", "goals", []), ("kept", "goals", []), ("filtered", "checks", ["blurry"]),
            ("filtered", "filter", ["decision=filter"]), ("error", "checks", ["corrupt"]),
            ("kept", "goals", []), ("filtered", "checks", ["dark", "blurry"])]
    for i, (status, stage, reasons) in enumerate(spec):
        path = root / "images" / f"img{i}.jpg"
        Image.new("RGB", (120, 90), (30 * i, 200 - 20 * i, 90)).save(path)
        category = ["kitchen", "bazaar/indoor"][i % 2]
        n_pairs = 2 if status == "kept" else 0
        decisions.append({**{n: None for n in DECISION_SCHEMA.names}, "image_id": f"im{i}", "image_path": str(path),
                          "category": category, "status": status, "stage": stage, "reasons": reasons,
                          "n_pairs": n_pairs, "error": "cannot identify image file" if status == "error" else None})
        pairs += [{**{n: None for n in PAIR_SCHEMA.names}, "pair_id": f"p{i}-{k}", "image_id": f"im{i}",
                   "image_path": str(path), "request": f"Put away item {k} of image {i}", "request_index": k}
                  for k in range(n_pairs)]
    ShardWriter(str(root / "pairs"), id_column="pair_id", schema=PAIR_SCHEMA).write(pairs)
    ShardWriter(str(root / "decisions"), id_column="image_id", schema=DECISION_SCHEMA).write(decisions)
    write_json_atomic(root / "summary.json", {"job": "prepare", "status": "ok", "input": "places",
                                              "totals": {"decisions": 7, "kept": 3, "filtered": 3, "errors": 1}})
    return root


@needs_chromium
@pytest.mark.timeout(120)
def test_prepare_report_contact_sheet_and_filters(tmp_path, browser):
    run = make_prepare_dir(tmp_path / "prepare")
    html = report_of(run)
    assert "Put away item 1 of image 5" in html  # the requests of a kept image
    assert "filtered: blurry" in html and "keep rate by category" in html
    assert check_page(browser, run / "report.html", tmp_path, "prepare") == 7
    choose(browser, "status", "filtered")
    assert sorted(c["reason"] for c in visible_cards(browser)) == ["blurry", "dark", "decision=filter"]
    choose(browser, "category", "kitchen")
    # even images are kitchen ones: img2 (blurry) and img6 (dark, blurry); img4 is an error, img0 is kept
    assert sorted(c["reason"] for c in visible_cards(browser)) == ["blurry", "dark"]
    assert browser.errors == []


# --- train -----------------------------------------------------------------------------------

def make_train_dir(root: Path) -> Path:
    """The storage layout Ray Train's RayTrainReportCallback leaves: per rate, checkpoints holding
    the Hugging Face trainer_state.json with the loss log so far."""
    storage = root / "checkpoints"
    trials = []
    for rate, scale in ((1e-5, 1.0), (3e-5, 0.8)):
        for n, step in enumerate((4, 8)):
            log = [{"step": s, "loss": scale * (2.0 - 0.1 * s)} for s in range(1, step + 1)]
            log += [{"step": e, "eval_loss": scale * (1.9 - 0.1 * e)} for e in (4, 8) if e <= step]
            folder = storage / f"lr-{rate:g}" / f"checkpoint_00000{n}" / "checkpoint"
            folder.mkdir(parents=True)
            (folder / "trainer_state.json").write_text(json.dumps({"global_step": step, "log_history": log}))
        trials.append({"learning_rate": rate, "best_dev_loss": scale * 1.1, "first_loss": scale * 1.9,
                       "last_loss": scale * 1.2, "steps": 8})
    write_json_atomic(root / "summary.json", {"job": "train", "status": "ok", "best_learning_rate": 3e-5,
                                              "best_dev_loss": 0.88, "best_checkpoint": str(storage / "best"),
                                              "trials": trials})
    return root


@needs_chromium
@pytest.mark.timeout(120)
def test_train_report_draws_both_curves_per_rate(tmp_path, browser):
    run = make_train_dir(tmp_path / "train")
    html = report_of(run)
    assert html.count("<polyline") == 4  # loss and dev loss, two rates each
    assert "lr-3e-05: 8, 0.96" in html  # the last training loss point of the chosen rate (0.8 * 1.2)
    assert str(run / "checkpoints" / "best") in html
    browser.open(run / "report.html")
    assert browser.js("document.querySelectorAll('svg polyline').length") == 4
    shoot(browser, tmp_path, "train")
    assert browser.errors == []


# --- evaluate (the real job; its report comes from run_job's hook) ----------------------------

@needs_chromium
@pytest.mark.timeout(180)
def test_evaluate_report_from_the_job_table1_intervals_and_judgments(tmp_path, monkeypatch, browser):
    run = make_distill_run(tmp_path / "distill")
    monkeypatch.setenv(KEY_ENV, KEY)
    with FakeOpenAIServer(responder=responder) as server:
        code = run_job("evaluate", EvaluateConfig, run_evaluation,
                       [f"input={run}", f"output_dir={tmp_path / 'out'}", "run_name=judge", "wandb.mode=disabled",
                        f"judge.model.openai.base_url={server.base_url}", f"judge.model.openai.api_key_env={KEY_ENV}"])
    assert code == 0
    report = tmp_path / "out" / "judge" / "report.html"
    html = report.read_text()
    assert "Table 1" in html and "40 [" in html  # Overall Imp. 40 with its interval
    assert "<circle" in html  # the Imp. chart
    assert KEY not in html
    total = check_page(browser, report, tmp_path, "evaluate")
    assert total == 6  # every judged pair (the failed row e4 has no pair)
    # "always A" answers make Ordering disagree between the orders: those cards come first
    first = browser.js("document.querySelector('.card').dataset.disagree")
    assert first != "none"
    choose(browser, "overall", "baseline")
    assert [c["overall"] for c in visible_cards(browser)] == ["baseline"]  # e5, the shorter plan
    assert browser.errors == []


# --- embodied ----------------------------------------------------------------------------------

@needs_chromium
@pytest.mark.timeout(240)
def test_embodied_report_and_gallery_share_the_page(tmp_path, browser):
    from selfrevision.report.embodied import write_gallery
    from selfrevision.sim.evaluation import run_cases
    from selfrevision.sim.report import write_block_table, write_label_sheet
    from selfrevision.sim.scenes import build_cases
    from tests.fixtures.sim import FIXTURES, fast_config

    config = fast_config(goals=["x", "o"])
    cases = [c for c in build_cases(config) if c.scene.name == "blocks6_0"]
    plan = (FIXTURES / "x_plan_blocks6_0.txt").read_text()
    out = tmp_path / "emb"
    records = run_cases(cases, [plan] * len(cases), config, out, model="fixture", method="p0")
    write_block_table(records, out)
    write_gallery(records, out)
    write_label_sheet(records, out)
    write_text_atomic(out / "cases.jsonl", "".join(json.dumps(r, default=str) + "\n" for r in records))
    write_json_atomic(out / "summary.json", {"job": "evaluate", "suite": "embodied", "status": "ok",
                                             "cases": len(records), "executor": "block"})
    html = report_of(out)
    assert "Table 4" in html and "fixture/p0/blocks6_0/x" in html
    assert page.CSS in (out / "gallery.html").read_text()  # one style for both
    assert check_page(browser, out / "report.html", tmp_path, "embodied") == 2
    choose(browser, "verdict", "success")
    assert [c["goal"] for c in visible_cards(browser)] == ["x"]
    assert browser.errors == []


def test_examples_finished_over_the_run_follow_each_examples_own_finish_time():
    """One shard whose examples finished 0, 30 and 90 s apart draws three steps, not the single dot a
    shard's write time gave; a shard from before ``finished_at`` still counts by its write time."""
    from selfrevision.report.distill import ModelStats, _throughput

    stats = ModelStats()
    base = {"error": None, "improved": False, "rounds": 1, "n_calls": 3, "prompt_tokens": 1, "completion_tokens": 1,
            "wall_time_s": 2.0, "engine_time_s": 1.0, "flags": "{}"}
    for at in (1000.0, 1030.0, 1090.0):
        stats.add({**base, "finished_at": at}, [])
    assert _throughput(stats.finish_times) == [(0.0, 0.0), (0.0, 1.0), (0.5, 2.0), (1.5, 3.0)]
    assert _throughput([(1000.0, 4)]) == [(0.0, 0.0), (0.0, 4.0)]  # an old shard: its rows at its mtime


def test_the_time_chart_sets_this_starts_wall_time_beside_its_engines_busy_time():
    """Summed per-example engine time overstates a run whose examples overlap (885 s against a 55 s run);
    the chart compares this start's wall time with the summed engine-busy shares of the examples it
    finished (an earlier start's examples left out), and says so where a run recorded neither."""
    from selfrevision.report.distill import ModelStats, _model_sections

    stats = ModelStats(since=1000.0)
    base = {"error": None, "improved": False, "rounds": 1, "n_calls": 3, "prompt_tokens": 1, "completion_tokens": 1,
            "wall_time_s": 50.0, "engine_time_s": 40.0, "flags": "{}"}
    for at, busy in ((900.0, 30.0), (1010.0, 12.5), (1050.0, 20.0)):
        stats.add({**base, "finished_at": at, "engine_busy_s": busy}, [])
    html = _model_sections("m", stats, {}, 55.0)
    assert "<h3>this start&#x27;s time, s</h3>" in html
    assert "<title>this start&#x27;s wall time: 55 s</title>" in html
    assert "<title>engines busy (a call in flight), summed over replicas: 32.5 s</title>" in html
    assert "no wall time or engine busy time" in _model_sections("m", ModelStats(), {}, 55.0)
