"""The ``peers`` suite: the platform against Ray Data LLM, the tool a user would take instead.

Both contenders run in one Ray instance, alternately, ``reps`` times, against the ``latency``
suite's seeded server (:class:`~benchmarks.latency.DelayedChatServer`: its own process on
127.0.0.1, lognormal delays with median 0.4 s, sigma 0.6, capped at 5 s), with the same request
lanes (64 at ``scale=1``):

- ``single_shot``: prepare's two calls per image (the quality filter, then goal generation for the
  images it keeps) over generated scenes that all pass prepare's CPU checks. The platform is the
  prepare job (:func:`pipelines.prepare_job.run_prepare`: one replica, the openai engine with
  ``max_concurrency`` = lanes, images sent as stored); Ray Data LLM is a filter processor, a
  ``filter`` on the kept rows, then a goals processor (``HttpRequestProcessorConfig`` with
  ``preprocess`` building the request and ``postprocess`` parsing the reply, as its documentation
  shows), half the lanes each;
- ``loop``: ``crv`` over 256 examples through the distill job (one replica, ``loop.max_active`` =
  lanes) against the loop chained as Ray Data LLM processors (:mod:`benchmarks.peers_chain`: one
  processor per call kind and attempt, unrolled to ``max_rounds``, finished rows passed around);
- ``loop_vllm``: the loop on vLLM on CPU, the platform against Ray Data LLM's
  ``vLLMEngineProcessorConfig`` chain on the same tiny checkpoint, greedy, in the vLLM
  environment (:mod:`benchmarks.peers_vllm`), plus the distill suite's vLLM figures (the platform
  against the reference style, the ceiling vLLM's own step time sets and where the platform's time
  went beside vLLM's steps).

Ray Data LLM's HTTP stage sends one batch's requests one after another: ``HttpRequestUDF``
creates them first but awaits each before sending the next (aiohttp's ``session.post`` only sends
when awaited), whatever ``qps`` and ``batch_size`` say; so ``concurrency`` (its actor count, fixed
here, as ``(n, n)``: an int is an autoscaling pool from one actor), what its documentation calls
the number of concurrent requests, is its number of lanes, each actor a Ray worker process. It can
still have more requests in flight than that: Ray Data runs up to 4 batches of an actor task's
input at once in an async UDF (``RAY_DATA_DEFAULT_ASYNC_BATCH_UDF_MAX_CONCURRENCY``), so its
``max_in_flight`` may pass the lanes (5 on 4 lanes at ``scale=1/16``), which the platform never
does. It is left as a user of Ray Data LLM gets it: it can only favour the peer. ``qps`` stays
unset (no rate cap: it could only slow a lane). Its batches are small (:func:`batch_rows`) so
that every actor has rows to send.

What "same" compares: ``same_requests`` is true when both contenders' multisets of request bodies
are equal, each body hashed as canonical JSON (model, messages with the prompt text and the
image's data URL, temperature, top_p, max_tokens, seed; a field sent as ``null`` counts as absent,
see :func:`~benchmarks.latency.without_nulls`). The server's delays and replies depend on the body
alone, so equal bodies also mean both waited the same times. ``same_outputs`` compares each
image's decision and number of goals, or each example's final plan and every reply it got.

Figures per contender: wall time (median; the run as a user starts it, in a running Ray: actor
start-up included), calls/s over it, and from the server's record of every request: calls, the
most in flight at once, the share of lane-seconds busy (``whole_run``, and for the single shot
``steady``: first call until the last image's filter call went out), and where the wall time went
(``before_first_call_s``, ``no_call_in_flight_s``: seconds with nothing in flight, start-up and
the chain's step barriers among them). ``ratio`` is the platform's calls/s (examples/s for the
loops) over Ray Data LLM's.
"""

from __future__ import annotations

import base64
import csv
import json
import math
import os
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.harness import alternate, machine_info, throughput_ratio
from benchmarks.latency import CAP_S, MEDIAN_S, SIGMA, DelayedChatServer, lane_phases
from benchmarks.latency_job import write_pairs
from benchmarks.peers_chain import Call, Step, advance, chain_steps, request_for, run_chain, start_row
from benchmarks.prepare import FILTER_KEEP, GOALS
from selfrevision.config.loader import load_config
from selfrevision.distill.config import DistillConfig
from selfrevision.engines.base import derive_seed
from selfrevision.io import read_shards
from selfrevision.paths import conf_dir
from selfrevision.prepare.config import CallConfig, PrepareConfig
from selfrevision.prepare.filter import READERS
from selfrevision.prepare.goals import parse_goals
from selfrevision.prepare.sources import image_id
from selfrevision.prompts import get_prompt
from selfrevision.runtime import RunContext

LANES = 64
IMAGES = 1024
EXAMPLES = 256
# crv's attempts for both loops: R rounds of M (1 + 3*M*R processors in the chain: 13).
LOOP = {"max_rounds": 2, "revisions_per_round": 2}
BATCH_ROWS = 4
MODEL = "delayed"
# The filter keeps 4 images in 5 (chosen by the request body, so both contenders keep the same).
FILTER_REJECT = '{"blurry": "ok", "darkness": "ok", "zoomed-in": "zoomed-in", "far-out": "ok", "decision": "filter"}'
FILTER_REPLIES = (FILTER_KEEP,) * 4 + (FILTER_REJECT,)
# The suite's parts, in the order they run (``python jobs/benchmark.py peers.loop_vllm`` runs one).
PARTS = ("single_shot", "loop", "loop_vllm")
TARGETS = {"single_shot": 1.0, "loop": 2.0, "loop_vllm": 2.0, "ceiling_share": 0.95}
# Ray Data LLM's pre/postprocess tasks: small, so they never wait for a core the actors hold.
MAP_ARGS = {"num_cpus": 0.25}


# --------------------------------------------------------------------------- requests, both sides

def chat_payload(image_url: str, call: Call, model: str = MODEL) -> dict[str, Any]:
    """The chat-completions body the openai engine sends for ``call`` (image first, then the text;
    a setting left ``None`` is not sent)."""
    content = [{"type": "image_url", "image_url": {"url": image_url}}, {"type": "text", "text": call.text}]
    sampling = {"temperature": call.temperature, "top_p": call.top_p, "max_tokens": call.max_tokens,
                "seed": call.seed}
    return {"model": model, "messages": [{"role": "user", "content": content}],
            **{key: value for key, value in sampling.items() if value is not None}}


def reply_text(response: dict[str, Any]) -> str:
    return response["choices"][0]["message"]["content"] or ""


def data_url(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def jpeg_url(path: str) -> str:
    """A picture as the openai engine sends a decoded image (``image_format: jpeg``): RGB, JPEG at
    quality 95."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    with Image.open(path) as image:
        image.convert("RGB").save(buffer, format="JPEG", quality=95)
    return data_url(buffer.getvalue(), "image/jpeg")


def batch_rows(n: int, lanes: int) -> int:
    """Rows per Ray Data LLM batch: at most :data:`BATCH_ROWS`, and few enough that each of the
    ``lanes`` actors gets batches (its requests go one at a time)."""
    return max(1, min(BATCH_ROWS, n // max(lanes, 1)))


def http_processor(url: str, lanes: int, n: int, preprocess: Callable, postprocess: Callable, cpu_per_lane: float):
    """A Ray Data LLM HTTP processor with ``lanes`` actors (a fixed pool) for ``n`` rows."""
    from ray.data.llm import HttpRequestProcessorConfig, build_processor

    config = HttpRequestProcessorConfig(url=url, concurrency=(lanes, lanes), batch_size=batch_rows(n, lanes),
                                        http_request_stage={"num_cpus": cpu_per_lane})
    return build_processor(config, preprocess=preprocess, postprocess=postprocess,
                           preprocess_map_kwargs=MAP_ARGS, postprocess_map_kwargs=MAP_ARGS)


# --------------------------------------------------------------------------- the server's record

def in_flight_peak(records: list[tuple]) -> int:
    events = sorted([(r[0], 1) for r in records] + [(r[1], -1) for r in records])
    peak = current = 0
    for _, step in events:
        current += step
        peak = max(peak, current)
    return peak


def idle_seconds(records: list[tuple], start: float, end: float) -> float:
    """Seconds of ``[start, end]`` with no request in flight."""
    busy, reach = 0.0, start
    for a, b, *_ in sorted(records):
        a, b = max(a, reach), min(b, end)
        if b > a:
            busy += b - a
            reach = b
    return round(end - start - busy, 3)


def record_figures(records: list[tuple], span: tuple[float, float], lanes: int, mean_delay: float,
                   admitted_label: str | None) -> dict[str, Any]:
    """One run's figures from the server's record of its requests (``span``: the run's start, end);
    steady state ends when the last request labelled ``admitted_label`` went out (none without one)."""
    start, end = span
    intervals = [(r[0], r[1]) for r in records]
    admitted = max((r[0] for r in records if r[3] == admitted_label), default=min(a for a, _ in intervals))
    phases = lane_phases(intervals, lanes, admitted, max(b for _, b in intervals), mean_delay)
    steady = {"steady": phases["steady"]} if admitted_label else {}
    return {"calls": len(records), "calls_by_label": dict(Counter(r[3] for r in records)),
            "max_in_flight": in_flight_peak(records), **steady, "whole_run": phases["whole_run"],
            "before_first_call_s": round(min(a for a, _ in intervals) - start, 3),
            "no_call_in_flight_s": idle_seconds(records, start, end)}


def step_figures(spans: list[dict], records: list[tuple]) -> dict[str, Any]:
    """Where a chain's steps spent their time, from their spans and the requests made in each:
    before the step's first call (splitting the rows, starting its actors), while its calls ran
    (first call out to last reply in), and after its last reply (its output materialized)."""
    steps = []
    for entry in spans:
        start, end = entry["span"]
        inside = [r for r in records if start <= r[0] <= end]
        first, last = min(r[0] for r in inside), max(r[1] for r in inside)
        steps.append({"step": entry["step"], "rows": entry["rows"], "seconds": round(end - start, 3),
                      "to_first_call_s": round(first - start, 3), "calls_s": round(last - first, 3),
                      "after_last_reply_s": round(end - last, 3)})
    totals = {key: round(sum(s[key] for s in steps), 3)
              for key in ("seconds", "to_first_call_s", "calls_s", "after_last_reply_s")}
    return {"count": len(steps), **totals, "per_step": steps}


def measured(server: DelayedChatServer, fn: Callable[[], tuple[Any, dict]]) -> Callable[[], dict[str, Any]]:
    """``fn`` (returning its outcome and details) as a contender: also its span, the server's
    records of its requests and the peak memory of this process and all its children (the Ray
    instance's workers; the server's process too, the same for both contenders)."""
    from benchmarks.prepare import MemorySampler

    def run() -> dict[str, Any]:
        before = len(server.requests)
        sampler = MemorySampler(interval_s=0.2)
        sampler.start()
        start = time.time()
        try:
            outcome, detail = fn()
        finally:
            end = time.time()
            peak = sampler.stop()
        return {"outcome": outcome, "detail": detail, "span": (start, end), "peak_rss": peak,
                "records": server.requests[before:]}
    return run


def contender_figures(timing: dict[str, Any], lanes: int, mean_delay: float, admitted_label: str | None) -> dict:
    last = timing["result"]
    records = last["records"]
    figures = record_figures(records, last["span"], lanes, mean_delay, admitted_label)
    if "chain" in last["detail"]:
        figures["chain_steps"] = step_figures(last["detail"]["chain"], records)
    return {"wall_s": timing["times_s"], "median_wall_s": timing["median_s"], **figures,
            "peak_rss_mb": {k: last["peak_rss"][k] for k in ("total_mb", "ray_process_count")}}


def compare(server: DelayedChatServer, contenders: dict[str, Callable], reps: int, lanes: int,
            items: int, admitted_label: str | None) -> dict[str, Any]:
    """Both contenders alternately; their figures, the ratio of their rates and the request check."""
    timings = alternate({name: measured(server, fn) for name, fn in contenders.items()}, reps)
    platform, peer = timings["platform"], timings["ray_data_llm"]
    rates = throughput_ratio(platform, peer, items)
    digests = {name: Counter(r[2] for r in t["result"]["records"]) for name, t in timings.items()}
    return {
        "ratio": rates["ratio"],
        "platform": {**contender_figures(platform, lanes, server.mean_delay_s, admitted_label),
                     "per_s": rates["fast_per_s"]},
        "ray_data_llm": {**contender_figures(peer, lanes, server.mean_delay_s, admitted_label),
                         "per_s": rates["slow_per_s"]},
        "same_requests": digests["platform"] == digests["ray_data_llm"],
        "outputs": {name: t["result"]["outcome"] for name, t in timings.items()},
    }


# --------------------------------------------------------------------------- single shot (prepare)

def write_images(folder: Path, n: int) -> list[str]:
    """``n`` distinct 320x240 table scenes as JPEG files that pass prepare's checks; their names."""
    from benchmarks.distill import scene

    folder.mkdir(parents=True, exist_ok=True)
    names = [f"scene{i:05d}.jpg" for i in range(n)]
    for i, name in enumerate(names):
        scene(i).save(folder / name, format="JPEG", quality=90)
    return names


def prepare_config(server: DelayedChatServer, images: Path, work: Path, lanes: int) -> PrepareConfig:
    return load_config(PrepareConfig, conf_dir() / "prepare.yaml", [
        f"input={images}", f"output_dir={work}", "select.categories=all", "select.per_category=null",
        "wandb.mode=disabled", "progress=false", "models.0.name=teacher", f"models.0.path={MODEL}",
        "models.0.num_cpus=0.25", "models.0.batch_size=16", f"models.0.max_concurrent_batches={math.ceil(lanes / 16)}",
        f"models.0.openai.base_url={server.base_url}", f"models.0.openai.max_concurrency={lanes}",
        "models.0.openai.timeout_s=60", "models.0.openai.image_format=original",
    ])


def platform_prepare(cfg: PrepareConfig, work: Path) -> tuple[dict[str, int], dict]:
    """The prepare job; each image's number of goals (-1: filtered)."""
    from pipelines.prepare_job import run_prepare

    name = f"prepare-{time.monotonic_ns()}"
    run_prepare(cfg.model_copy(update={"run_name": name}), RunContext(work / name, time.time()))
    decisions = read_shards(str(work / name / "decisions"), columns=["image_id", "status", "n_pairs"]).to_pylist()
    return {d["image_id"]: (d["n_pairs"] if d["status"] == "kept" else -1) for d in decisions}, {}


def stage_call(call: CallConfig, text: str, key: str, seed: int) -> Call:
    """What prepare's asker sends first for ``key`` (a seed only on sampled calls)."""
    sampled = call.send_seed and not (call.temperature is not None and call.temperature <= 0)
    return Call(text, call.temperature, call.top_p, call.max_tokens, derive_seed(seed, key, 0) if sampled else None)


def ray_prepare(cfg: PrepareConfig, images: Path, names: list[str], lanes: int) -> tuple[dict[str, int], dict]:
    """Filter processor -> kept rows -> goals processor; each image's number of goals (-1: filtered)."""
    import ray

    url = f"{cfg.models[0].openai.base_url}/chat/completions"
    filter_cfg, goals_cfg, seed = cfg.filter, cfg.goals, cfg.seed
    filter_text, goal_text = get_prompt(filter_cfg.prompt).render(), get_prompt(goals_cfg.prompt).render()
    parse, keep = READERS[filter_cfg.parsing]
    half = max(1, lanes // 2)

    def filter_request(row: dict) -> dict:
        url_ = data_url(Path(row["path"]).read_bytes(), "image/jpeg")
        call = stage_call(filter_cfg, filter_text, f"filter/{row['image_id']}", seed)
        return {"image_url": url_, "payload": chat_payload(url_, call)}

    def filter_verdict(row: dict) -> dict:
        parsed = parse(reply_text(row["http_response"]), filter_cfg.keep_if)
        kept = parsed.ok and keep(parsed.value, filter_cfg.keep_if).keep
        return {"image_id": row["image_id"], "image_url": row["image_url"], "kept": kept}

    def goals_request(row: dict) -> dict:
        call = stage_call(goals_cfg, goal_text, f"goals/{row['image_id']}", seed)
        return {"payload": chat_payload(row["image_url"], call)}

    def goals_reply(row: dict) -> dict:
        goals = parse_goals(reply_text(row["http_response"]), goals_cfg.requests_per_image)
        return {"image_id": row["image_id"], "goals": len(goals.value) if goals.ok else 0}

    rows = [{"image_id": image_id(name), "path": str(images / name)} for name in names]
    filters = http_processor(url, half, len(rows), filter_request, filter_verdict, 1 / lanes)
    kept = filters(ray.data.from_items(rows)).filter(lambda row: row["kept"])
    goals = http_processor(url, half, len(rows), goals_request, goals_reply, 1 / lanes)(kept).take_all()
    outcome = {row["image_id"]: -1 for row in rows}
    outcome.update({row["image_id"]: row["goals"] for row in goals})
    return outcome, {}


def single_shot(lanes: int, n_images: int, reps: int, work: Path) -> dict[str, Any]:
    canned = {"filter": (get_prompt("image_filter").text[:60], FILTER_REPLIES),
              "goals": (get_prompt("goal_generation").text[:60], (GOALS,))}
    images = work / "images"
    names = write_images(images, n_images)
    with DelayedChatServer(canned=canned) as server:
        cfg = prepare_config(server, images, work / "runs", lanes)
        report = compare(server, {"platform": lambda: platform_prepare(cfg, work / "runs"),
                                  "ray_data_llm": lambda: ray_prepare(cfg, images, names, lanes)},
                         reps, lanes, n_images, admitted_label="filter")
    outputs = report.pop("outputs")
    calls = report["platform"]["calls"]
    for side in ("platform", "ray_data_llm"):  # per_s above is images/s: the suite reports calls/s
        report[side]["calls_per_s"] = round(report[side].pop("per_s") * calls / n_images, 2)
    kept = sum(v >= 0 for v in outputs["platform"].values())
    return {"images": n_images, "lanes": lanes, "kept": kept, **report,
            "same_outputs": outputs["platform"] == outputs["ray_data_llm"]}


# --------------------------------------------------------------------------- the loop (distill)

def distill_config(server: DelayedChatServer, pairs: Path, work: Path, lanes: int) -> DistillConfig:
    return load_config(DistillConfig, conf_dir() / "distill.yaml", [
        f"input={pairs}", f"output_dir={work}", "wandb.mode=disabled", "samples_to_log=0",
        "loop.strategy=crv", f"loop.max_active={lanes}", *(f"loop.{key}={value}" for key, value in LOOP.items()),
        f"models=[{{name: teacher, engine: openai, path: {MODEL}, num_cpus: 0.25}}]",
        f"models.0.openai.base_url={server.base_url}", f"models.0.openai.max_concurrency={lanes}",
        "models.0.openai.timeout_s=60",
    ])


def platform_distill(cfg: DistillConfig, work: Path) -> tuple[dict[str, tuple[str, list]], dict]:
    """The distill job; each example's final plan and every reply of its trace."""
    from pipelines.distill_job import run_distill

    name = f"distill-{time.monotonic_ns()}"
    run_distill(cfg.model_copy(update={"run_name": name}), RunContext(work / name, time.time()))
    rows = read_shards(str(work / name / "teacher" / "shards"), columns=["example_id", "final_plan", "trace"])
    return {r["example_id"]: (r["final_plan"], [s["output"] for s in json.loads(r["trace"])])
            for r in rows.to_pylist()}, {}


def loop_rows(pairs: Path, encode: Callable[[str], Any]):
    """The pairs as the chain's first rows (image read once per example, its id as the job derives it)."""
    import hashlib

    import ray

    from selfrevision.data.pairs import example_id

    with open(pairs / "requests.csv", newline="") as handle:
        items = [{"path": str(pairs / r["image"]), "request": r["request"].strip()}
                 for r in csv.DictReader(handle)]

    def start(item: dict) -> dict:
        digest = hashlib.blake2b(Path(item["path"]).read_bytes(), digest_size=16).hexdigest()
        return start_row(example_id(digest, item["request"]), item["request"], encode(item["path"]))

    return ray.data.from_items(items).map(start, **MAP_ARGS)


def ray_distill(cfg: DistillConfig, pairs: Path, lanes: int) -> tuple[dict[str, tuple[str, list]], dict]:
    """The loop as chained Ray Data LLM processors; each example's final plan and every reply."""
    url, loop = f"{cfg.models[0].openai.base_url}/chat/completions", cfg.loop

    def processor_for(step: Step, n: int):
        def request(row: dict) -> dict:
            return {"payload": chat_payload(row["image"], request_for(row, step, loop))}

        def reply(row: dict) -> dict:
            return advance(row, step, reply_text(row["http_response"]), loop)

        return http_processor(url, min(lanes, n), n, request, reply, 1 / lanes)

    rows, spans = run_chain(loop_rows(pairs, jpeg_url), chain_steps(loop), processor_for)
    return {r["example_id"]: (r["final_plan"], json.loads(r["replies"])) for r in rows}, {"chain": spans}


def loop(lanes: int, n_examples: int, reps: int, work: Path) -> dict[str, Any]:
    pairs = write_pairs(work / "pairs", n_examples)  # an image folder with requests.csv, as the job reads it
    with DelayedChatServer() as server:
        cfg = distill_config(server, pairs, work / "runs", lanes)
        report = compare(server, {"platform": lambda: platform_distill(cfg, work / "runs"),
                                  "ray_data_llm": lambda: ray_distill(cfg, pairs, lanes)},
                         reps, lanes, n_examples, admitted_label=None)
    outputs = report.pop("outputs")
    for side in ("platform", "ray_data_llm"):
        report[side]["examples_per_s"] = report[side].pop("per_s")
    return {"examples": n_examples, "lanes": lanes, "strategy": "crv", **LOOP,
            "processors": len(chain_steps(cfg.loop)), **report,
            "same_outputs": outputs["platform"] == outputs["ray_data_llm"]}


# --------------------------------------------------------------------------- the suite

def targets(report: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each target with its figure and whether it is met (``None``: not measured in this report)."""
    vllm = report.get("loop_vllm", {})
    figures = {"single_shot": report.get("single_shot", {}).get("ratio"), "loop": report.get("loop", {}).get("ratio"),
               "loop_vllm": vllm.get("ratio"), "ceiling_share": vllm.get("ceiling_share")}
    return {name: {"target": goal, "value": figures[name],
                   "met": None if figures[name] is None else bool(figures[name] >= goal)}
            for name, goal in TARGETS.items()}


def run(scale: float = 1.0, reps: int = 3, parts: tuple[str, ...] = PARTS,
        save: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """The ``parts`` named (all by default), in the suite's order; ``save`` gets the report after
    each part, so a long run keeps the parts it finished (a full-scale loop chain takes most of an hour)."""
    import ray

    from benchmarks import peers_vllm
    from selfrevision.runtime import start_local_ray

    lanes = max(2, round(LANES * min(scale, 1.0)))
    n_images, n_examples = max(2 * lanes, round(IMAGES * scale)), max(2 * lanes, round(EXAMPLES * scale))
    load_before = os.getloadavg()
    report: dict[str, Any] = {"server": {"median_s": MEDIAN_S, "sigma": SIGMA, "cap_s": CAP_S}, "reps": reps,
                              "machine": machine_info()}

    def finished(part: str, figures: dict[str, Any]) -> None:
        report[part] = figures
        report["targets"] = targets(report)
        report["load_average"] = {"start": [round(x, 2) for x in load_before],
                                  "end": [round(x, 2) for x in os.getloadavg()]}
        if save is not None:
            save(report)

    if {"single_shot", "loop"} & set(parts):  # the parts on the latency server, in one Ray instance
        owns_ray = not ray.is_initialized()
        if owns_ray:
            start_local_ray(None, log_to_driver=False)
        ray.data.DataContext.get_current().enable_progress_bars = False
        try:
            with tempfile.TemporaryDirectory(prefix="peers-") as tmp:
                if "single_shot" in parts:
                    finished("single_shot", single_shot(lanes, n_images, reps, Path(tmp) / "single"))
                if "loop" in parts:
                    finished("loop", loop(lanes, n_examples, reps, Path(tmp) / "loop"))
        finally:
            if owns_ray:
                ray.shutdown()
    if "loop_vllm" in parts:
        finished("loop_vllm", peers_vllm.run_worker(scale, reps))
    return report
