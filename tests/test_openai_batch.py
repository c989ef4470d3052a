"""``openai.mode: batch``: the Batch API runner against a local files-and-batches server, the asker's
batch rounds, the judge and prepare in batch mode, resuming a submitted batch, and the batch price."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from pathlib import Path

import pytest
from PIL import Image

from selfrevision.config.schema import ModelConfig, Pricing
from selfrevision.cost import BATCH_DISCOUNT, cost_usd
from selfrevision.distill.config import DistillConfig
from selfrevision.engines import SamplingParams
from selfrevision.engines.asker import Asker, Query, as_text
from selfrevision.engines.openai_batch import BatchStore, chunked
from selfrevision.engines.openai_engine import OpenAIEngine
from selfrevision.prompts import ParseResult
from tests.fakes.openai_batch_server import FakeBatchServer
from tests.fakes.openai_server import RecordedRequest

PRICE = Pricing(input_per_mtok=2.0, output_per_mtok=8.0)


def custom_ids(server: FakeBatchServer, batch_id: str) -> list[str]:
    """The custom ids of a batch's uploaded lines, sorted."""
    data = server.files[server.batches[batch_id]["input_file_id"]].decode()
    return sorted(json.loads(line)["custom_id"] for line in data.splitlines())


def echo(request: RecordedRequest) -> str:
    """A reply that names the question, so a reply matched to the wrong query shows."""
    return f"answer to {request.texts()[-1]}"


def batch_model(server: FakeBatchServer, **settings) -> ModelConfig:
    openai = {"base_url": server.base_url, "mode": "batch", "batch_poll_s": 0.01, "batch_collect_s": 0.02,
              "backoff_initial_s": 0.001, "backoff_max_s": 0.01, "max_retries": 2, "timeout_s": 10.0, **settings}
    return ModelConfig(engine="openai", path="gpt-4o", pricing=PRICE, openai=openai)


def batch_asker(server: FakeBatchServer, folder: Path | None, retries: int = 0, **settings) -> Asker:
    model = batch_model(server, **settings)
    return Asker.for_model(model, SamplingParams(0.0, max_tokens=50), retries=retries, retry_temperature=0.7,
                           batch_stage="judge", batch_folder=str(folder) if folder else None)


def questions(n: int) -> list[Query]:
    return [Query(f"q{i}", f"question {i}") for i in range(n)]


def ask_all(asker: Asker, queries: list[Query], parse=as_text) -> dict:
    try:
        return asker.ask(queries, parse)
    finally:
        asker.close()


def test_a_stage_goes_as_one_batch_matched_back_by_custom_id_at_half_price(tmp_path):
    with FakeBatchServer(echo) as server:
        asker = batch_asker(server, tmp_path)
        answers = ask_all(asker, questions(7))
    assert {k: a.reply for k, a in answers.items()} == {f"q{i}": f"answer to question {i}" for i in range(7)}
    assert len(server.batches) == 1 and not server.sync_requests()
    uploaded = [json.loads(line) for line in server.files["file-1"].decode().splitlines()]
    assert custom_ids(server, "batch_1") == sorted(f"q{i}#0" for i in range(7))
    assert {line["url"] for line in uploaded} == {"/v1/chat/completions"}
    assert uploaded[0]["body"]["model"] == "gpt-4o" and uploaded[0]["body"]["max_tokens"] == 50
    assert asker.usage["prompt_tokens"] == 0 and asker.batch_usage["prompt_tokens"] == 7 * 2
    full = cost_usd(PRICE, asker.batch_usage["prompt_tokens"], asker.batch_usage["completion_tokens"])
    assert asker.cost_usd == pytest.approx(full * BATCH_DISCOUNT)
    # the batch's ids were recorded in the folder
    [entry] = BatchStore(str(tmp_path), "judge").load()
    assert entry["batch_id"] == "batch_1" and entry["input_file_id"] == "file-1" and len(entry["requests"]) == 7


def test_under_a_budget_the_pricing_query_goes_synchronously_and_the_rest_as_one_batch_at_its_price(tmp_path):
    """The budget's first admission waits for nothing else, so it is asked on the per-request path; the
    others, admitted once it has settled, make one batch; the budget spends what the asker reports."""
    from selfrevision.budget import Budget

    with FakeBatchServer(echo) as server:
        asker = batch_asker(server, tmp_path)
        asker.budget = budget = Budget(max_cost_usd=1.0)
        answers = ask_all(asker, questions(7))
    assert all(a.reply == f"answer to question {k[1:]}" for k, a in answers.items())
    [sync] = server.sync_requests()
    [batch] = server.batches
    in_batch = {f"question {line.split('#')[0][1:]}" for line in custom_ids(server, batch)}
    assert len(in_batch) == 6 and sync.texts()[-1] not in in_batch
    assert asker.usage["prompt_tokens"] == 2 and asker.batch_usage["prompt_tokens"] == 6 * 2
    assert budget.spent == pytest.approx(asker.cost_usd) and budget.settled == 7


def test_the_lines_of_an_expired_batch_it_did_not_run_are_asked_synchronously(tmp_path):
    with FakeBatchServer(echo, outcomes=["expired"]) as server:
        asker = batch_asker(server, tmp_path)
        answers = ask_all(asker, questions(6))
    assert all(a.reply == f"answer to question {a.key[1:]}" and a.error is None for a in answers.values())
    assert len(server.batch_requests()) == 3 and len(server.sync_requests()) == 3
    # the sync fallbacks cost the full price, the batch's lines half
    assert asker.usage["prompt_tokens"] == 3 * 2 and asker.batch_usage["prompt_tokens"] == 3 * 2


def test_a_partially_failed_batch_retries_its_failed_lines_in_a_next_batch(tmp_path):
    def flaky(request: RecordedRequest):
        first_batch = request.headers.get("x-fake-batch") == "batch_1"
        return (500, "overloaded") if first_batch and request.texts()[-1].endswith(("1", "3")) else echo(request)

    with FakeBatchServer(flaky) as server:
        answers = ask_all(batch_asker(server, tmp_path, batch_retries="batch"), questions(5))
    assert all(a.reply == f"answer to question {a.key[1:]}" for a in answers.values())
    assert len(server.batches) == 2 and not server.sync_requests()
    assert custom_ids(server, "batch_2") == ["q1#0~1", "q3#0~1"]


def test_a_failed_batch_is_asked_synchronously_and_a_client_error_line_is_the_reply_error(tmp_path):
    with FakeBatchServer(lambda r: (400, "bad image") if r.texts()[-1] == "question 2" else echo(r),
                         outcomes=["failed"]) as server:
        answers = ask_all(batch_asker(server, tmp_path), questions(3))
    assert len(server.sync_requests()) == 3  # the whole batch failed: every line sync
    assert answers["q2"].error and "bad image" in answers["q2"].error
    assert answers["q0"].reply == "answer to question 0"


def parse_yes(text: str) -> ParseResult:
    return ParseResult(text, "yes" in text, "yes")


@pytest.mark.parametrize("where", ["sync", "batch"])
def test_replies_that_do_not_parse_are_re_asked_in_a_next_batch_or_synchronously(tmp_path, where):
    def first_no(request: RecordedRequest):  # greedy first attempts say no, re-asks (sampled) say yes
        return "no" if request.json.get("temperature") == 0.0 else "yes"

    with FakeBatchServer(first_no) as server:
        asker = batch_asker(server, tmp_path, retries=2, batch_retries=where)
        answers = ask_all(asker, questions(4), parse_yes)
    assert all(a.ok and a.attempts == 2 for a in answers.values())
    assert len(server.batches) == (2 if where == "batch" else 1)
    assert len(server.sync_requests()) == (0 if where == "batch" else 4)
    assert asker.calls == 8 and asker.reasks == 4


def test_a_killed_job_picks_up_its_submitted_batch_instead_of_paying_twice(tmp_path):
    with FakeBatchServer(echo, polls=10**9) as server:  # the batch never finishes while the first run waits
        first = batch_asker(server, tmp_path)
        run = threading.Thread(target=lambda: asyncio.run(_ask_until_cancelled(first, questions(5))), daemon=True)
        run.start()
        deadline = time.monotonic() + 10
        while not (server.batches and BatchStore(str(tmp_path), "judge").load()[0]["batch_id"]):
            assert time.monotonic() < deadline, "the batch was never created"
            time.sleep(0.01)
        run.join(timeout=10)  # the first run gives up (a killed job)
        first.close()
        server.polls = 0
        answers = ask_all(batch_asker(server, tmp_path), questions(5))
    assert len(server.batches) == 1 and len(server.files) == 2  # one upload, one output file
    assert all(a.reply == f"answer to question {a.key[1:]}" for a in answers.values())


async def _ask_until_cancelled(asker: Asker, queries: list[Query]) -> None:
    try:
        await asyncio.wait_for(asker.ask_async(queries, as_text), timeout=2.0)
    except TimeoutError:
        pass


def test_a_job_killed_between_upload_and_record_finds_its_batch_by_the_uploaded_file(tmp_path):
    with FakeBatchServer(echo) as server:
        ask_all(batch_asker(server, tmp_path), questions(3))
        store = BatchStore(str(tmp_path), "judge")
        [entry] = store.load()
        store.save({**entry, "batch_id": None})  # as if killed after the batch's creation, before its record
        answers = ask_all(batch_asker(server, tmp_path), questions(3))
    assert len(server.batches) == 1 and answers["q1"].reply == "answer to question 1"
    assert BatchStore(str(tmp_path), "judge").load()[0]["batch_id"] == "batch_1"


def test_requests_changed_since_the_recorded_batch_are_submitted_anew(tmp_path):
    with FakeBatchServer(echo) as server:
        ask_all(batch_asker(server, tmp_path), questions(3))
        changed = [Query("q0", "question 0"), Query("q1", "another question 1"), Query("q9", "question 9")]
        answers = ask_all(batch_asker(server, tmp_path), changed)
    assert len(server.batches) == 2
    assert custom_ids(server, "batch_2") == ["q1#0", "q9#0"]
    assert answers["q1"].reply == "answer to another question 1" and answers["q0"].reply == "answer to question 0"


def test_large_stages_are_cut_into_batches_by_count_and_size():
    lines = {f"id{i}": b"x" * 10 for i in range(7)}
    assert [len(c) for c in chunked(lines, 3, 10**6)] == [3, 3, 1]
    assert [len(c) for c in chunked(lines, 100, 25)] == [2, 2, 2, 1]


def test_images_travel_in_the_lines_as_the_sync_engine_sends_them(tmp_path):
    image = Image.new("RGB", (16, 16), (200, 10, 10))
    with FakeBatchServer(echo) as server:
        model = batch_model(server)
        sync_body = asyncio.run(_sync_body(model, image))
        asker = Asker.for_model(model, SamplingParams(0.0, max_tokens=50), batch_stage="s", batch_folder=str(tmp_path))
        ask_all(asker, [Query("k", "what is this", image=image)])
    [line] = [json.loads(text) for text in server.files["file-1"].decode().splitlines()]
    assert line["body"] == sync_body


async def _sync_body(model: ModelConfig, image: Image.Image) -> dict:
    from selfrevision.engines.base import ChatRequest
    from selfrevision.engines.calls import chat_messages

    engine = OpenAIEngine(model)
    try:
        return await engine.request_body(ChatRequest(chat_messages("what is this", image),
                                                     SamplingParams(0.0, max_tokens=50)))
    finally:
        engine.close()


def test_distill_refuses_batch_mode_naming_the_key():
    with pytest.raises(ValueError, match=r"models\.0\.openai\.mode"):
        DistillConfig(models=[{"engine": "openai", "path": "gpt-4o", "openai": {"mode": "batch"}}])


def test_the_batch_price_is_half_the_sync_price():
    assert cost_usd(PRICE, 1_000_000, 1_000_000, batch=True) == pytest.approx(5.0)
    assert cost_usd(PRICE, 1_000_000, 1_000_000) == pytest.approx(10.0)


def test_the_judge_in_batch_mode_judges_every_pair_in_one_batch_and_a_rerun_reads_the_cache(tmp_path):
    from selfrevision.evaluate.cache import RecordCache
    from selfrevision.evaluate.config import JudgeConfig
    from selfrevision.evaluate.judge import PairTask, PairwiseJudge, judge_asker
    from selfrevision.evaluate.sources import Example, ImageStore

    images = ImageStore()
    examples = []
    for i in range(3):
        path = tmp_path / f"scene{i}.png"
        Image.new("RGB", (24, 24), (60 * i, 100, 30)).save(path)
        examples.append(Example(f"ex{i}", f"Bring me the cup {i}", str(path), images.identify(str(path), None)))
    prefers_a = json.dumps({c: "A" for c in ("Coverage", "Ordering", "Completeness", "Image-Grounded", "Overall")})
    tasks = [PairTask(e, f"1. Walk\n2. Take cup {i}", "1. Get cup") for i, e in enumerate(examples)]
    with FakeBatchServer(lambda request: prefers_a) as server:
        judge = JudgeConfig(model=batch_model(server).model_dump(exclude={"name"}))
        for _ in range(2):
            asker = judge_asker(judge, RecordCache(str(tmp_path / "cache" / "judgments")), images)
            try:
                verdicts = PairwiseJudge.from_config(asker, judge, seed=0).judge(tasks)
            finally:
                asker.close()
    assert len(server.batches) == 1 and len(server.batch_requests()) == 6 and not server.sync_requests()
    assert asker.calls == 0  # the rerun: every judgment cached
    assert all(v.outcomes["Overall"] == "tie" for v in verdicts)  # "A" in both orders: position bias, a tie
    assert BatchStore(str(tmp_path / "cache" / "batches"), "judge").load()[0]["batch_id"] == "batch_1"


@pytest.mark.timeout(240)
def test_prepare_in_batch_mode_decides_every_image_once_from_its_own_batch_line(ray_local, tmp_path):
    from selfrevision.io import read_shards
    from tests.fixtures import prepare_data as data
    from tests.fixtures.prepare_replies import PaperFormatServer
    from tests.test_prepare_pipeline import run

    widths = {f"{w}.jpg": w for w in (330, 331, 332, 335, 336, 337, 340, 341)}  # PaperFormatServer's cases
    folder = data.places365_tree(tmp_path / "places", {"kitchen": {
        name: data.encode(data.scene(w, 240, w)) for name, w in widths.items()}})
    with FakeBatchServer(PaperFormatServer()) as server:
        batch = [f"models.0.openai.base_url={server.base_url}", "models.0.openai.mode=batch",
                 "models.0.openai.batch_poll_s=0.05", "models.0.openai.batch_collect_s=0.2", "filter.retries=1",
                 "goals.retries=1"]
        summary = run(tmp_path / "out" / "run", f"input={folder}", *batch)
    rows = {Path(r["image_path"]).name: r for r in read_shards(str(tmp_path / "out" / "run" / "decisions")).to_pylist()}
    outcome = {name: (r["status"], r["stage"]) for name, r in rows.items()}
    assert outcome == {"330.jpg": ("kept", "goals"), "331.jpg": ("kept", "goals"), "332.jpg": ("kept", "goals"),
                       "335.jpg": ("filtered", "filter"), "336.jpg": ("filtered", "filter"),
                       "337.jpg": ("error", "filter"), "340.jpg": ("kept", "goals"), "341.jpg": ("error", "goals")}
    lines = [json.loads(text)["custom_id"] for b in server.batches.values()
             for text in server.files[b["input_file_id"]].decode().splitlines()]
    ids = {r["image_id"]: name for name, r in rows.items()}
    assert sorted(lines) == sorted([f"filter/{i}#0" for i in ids] + [
        f"goals/{i}#0" for i, name in ids.items() if outcome[name][1] == "goals"])  # each request in one batch
    # the re-asks of the unparsed replies (the filter's of 337 and 340, the goals' of 341) went synchronously
    assert len(server.sync_requests()) == 3
    usage = summary["this_run"]["usage"]
    assert usage["filter"]["calls"] == 8 + 2 and usage["goals"]["calls"] == 5 + 1
    assert [e["batch_id"] for e in BatchStore(str(tmp_path / "out" / "run" / "batches"),
                                              "gpt-4o-filter").load()]
