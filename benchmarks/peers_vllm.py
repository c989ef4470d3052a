"""The ``peers`` suite on vLLM (CPU): the platform's loop against Ray Data LLM's vLLM processor chain.

Runs as a worker in the vLLM environment (``python -m benchmarks.peers_vllm``, one JSON line, as
the distill suite's vLLM worker does), on the tiny Qwen2.5-VL checkpoint (vLLM eager on both
sides: :func:`model_config`), with the distill suite's loop (greedy ``crv``, M=2 attempts in one
round, :func:`benchmarks.distill.loop_config`) over its scenes, every reply wrapped as a one-step
plan (:class:`benchmarks.distill.StructuredReplies`) so that a random-weight model drives every
stage:

- ``platform``: :func:`~selfrevision.distill.run_examples` on the platform's vLLM engine (in this
  process, started once; its start-up is reported apart, ``startup_s``), prefix cache reset
  before every repetition;
- ``ray_data_llm``: the loop as a chain of ``vLLMEngineProcessorConfig`` processors
  (:mod:`benchmarks.peers_chain`, 7 processors), each with its own engine actor on the same
  checkpoint and the same vLLM settings, in a Ray instance started here. Its CPU stages are the
  two it needs (image parsing and chat template; the engine tokenizes the prompt and decodes the
  reply itself), a tenth of a core each; the chat template gets the message parts as a list
  (``chat_template_content_format: openai``), as the platform's processor renders them, and the
  image goes as a lossless PNG data URL of the same pixels.

Greedy decoding on the same tokens gives the same replies: ``same_outputs`` compares every reply
and final plan of every example. ``ratio`` is the platform's examples/s (its engine started and
warmed once, outside the timing, as a job's replica starts it once) over the chain's (each
processor starts its own engine inside the run, as it must); ``ratio_with_startup`` adds the
platform's engine start to its side. ``steps`` splits the chain's time into the time its calls
spent in vLLM and the rest (:func:`chain_time`).

:func:`run_worker` (run by :mod:`benchmarks.peers` in the project's environment) also runs the
distill suite's vLLM worker (:func:`benchmarks.distill.run_vllm_worker`, 3 runs in one process)
for the platform's ratio over the reference style, the ceiling vLLM's own step time sets and
where the platform's time went beside vLLM's steps (:func:`ceiling_figures`).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import time
from typing import Any

from benchmarks import distill as distill_suite
from benchmarks import engines as engine_suite
from benchmarks.peers_chain import Step, advance, chain_steps, request_for, run_chain, start_row

MODEL = "tiny:qwen2_5_vl"
# A tenth of a core per CPU stage actor: the engine's bundle takes the core they would wait for.
STAGE = {"num_cpus": 0.1}


def png_url(image) -> str:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return f"data:image/png;base64,{base64.b64encode(buffer.getvalue()).decode('ascii')}"


def model_config(path: str):
    """The benchmarks' vLLM model (:func:`benchmarks.engines.model_config`), eager: every processor
    of the chain starts an engine, and compiling each would only measure the compiler."""
    model = engine_suite.model_config("vllm", path)
    return model.model_copy(update={"vllm": model.vllm.model_copy(update={"enforce_eager": True})})


def engine_kwargs(path: str) -> dict[str, Any]:
    """The platform's vLLM settings (:func:`model_config`) as vLLM engine arguments."""
    settings = model_config(path).vllm.for_device()
    return {"dtype": "float32", "max_model_len": settings.max_model_len, "enforce_eager": True,
            "enable_prefix_caching": settings.enable_prefix_caching, "max_num_seqs": settings.max_num_seqs,
            "block_size": settings.block_size, "kv_cache_memory_bytes": int(settings.kv_cache_memory_gb * 2**30),
            "limit_mm_per_prompt": {"image": settings.max_images_per_prompt, "video": 0}}


def ray_chain(path: str, items: list, cfg) -> tuple[dict[str, tuple[str, list]], list[dict]]:
    """The loop as chained vLLM processors; each example's final plan and replies, and the steps' spans."""
    import ray
    from ray.data.llm import build_processor, vLLMEngineProcessorConfig

    from selfrevision.engines import Generation

    kwargs = engine_kwargs(path)

    def processor_for(step: Step, n: int):
        config = vLLMEngineProcessorConfig(
            model_source=path, engine_kwargs=kwargs, concurrency=1, batch_size=max(n, 1),
            placement_group_config={"bundles": [{"CPU": 1}]},
            prepare_multimodal_stage={**STAGE, "chat_template_content_format": "openai"},
            chat_template_stage=STAGE, tokenize_stage=False, detokenize_stage=False)

        def request(row: dict) -> dict:
            call = request_for(row, step, cfg)
            content = [{"type": "image_url", "image_url": {"url": row["image"]}}, {"type": "text", "text": call.text}]
            return {"messages": [{"role": "user", "content": content}],
                    "sampling_params": {"temperature": call.temperature, "top_p": call.top_p,
                                        "max_tokens": call.max_tokens}}

        def reply(row: dict) -> dict:
            generation = Generation(row["generated_text"], row["num_input_tokens"], 0)
            return advance(row, step, distill_suite.StructuredReplies._wrap(generation).text, cfg,
                           call_s=row["time_taken_llm"])

        return build_processor(config, preprocess=request, postprocess=reply,
                               preprocess_map_kwargs={"num_cpus": 0.1}, postprocess_map_kwargs={"num_cpus": 0.1})

    rows = ray.data.from_items([start_row(item.example_id, item.request, png_url(item.image)) for item in items])
    final, spans = run_chain(rows, chain_steps(cfg), processor_for)
    return {r["example_id"]: (r["final_plan"], json.loads(r["replies"])) for r in final}, spans


def chain_time(spans: list[dict]) -> dict[str, Any]:
    """Where the chain's time went: each step's seconds, and the part of them its calls spent in
    vLLM (the longest of its requests, submitted together); the rest is starting the step's actors
    and engine and moving its rows."""
    steps = {s["step"]: {"seconds": round(s["span"][1] - s["span"][0], 2), "in_vllm_s": round(s["call_s"], 2)}
             for s in spans}
    total = sum(s["seconds"] for s in steps.values())
    in_vllm = sum(s["in_vllm_s"] for s in steps.values())
    return {"seconds": round(total, 2), "in_vllm_s": round(in_vllm, 2), "outside_vllm_s": round(total - in_vllm, 2),
            "per_step": steps}


def compare(path: str, n: int, max_tokens: int, reps: int, revisions_per_round: int | None = None) -> dict[str, Any]:
    """Both contenders alternately, ``reps`` times, in this process (``revisions_per_round``
    overrides the distill suite's M, e.g. 1 for a 4-processor chain)."""
    from benchmarks.harness import alternate, throughput_ratio
    from selfrevision.distill import run_examples
    from selfrevision.engines import build_engine
    from selfrevision.runtime import start_local_ray

    cfg = distill_suite.loop_config(max_tokens, max_active=n,
                                    **({"revisions_per_round": revisions_per_round} if revisions_per_round else {}))
    items = distill_suite.examples(n)
    started = time.perf_counter()
    engine = build_engine(model_config(path))
    startup_s = time.perf_counter() - started
    list(run_examples(engine, distill_suite.examples(1), cfg))  # first call initialises vLLM's kernels: untimed
    start_local_ray(None, log_to_driver=False)
    import ray

    ray.data.DataContext.get_current().enable_progress_bars = False
    spans: list[list[dict]] = []

    def platform():
        engine.reset_prefix_cache()
        results = list(run_examples(distill_suite.StructuredReplies(engine), items, cfg))
        return {r.example_id: (r.final_plan, [s.output for s in r.trace]) for r in results}

    def peer():
        outcome, steps = ray_chain(path, items, cfg)
        spans.append(steps)
        return outcome

    try:
        timings = alternate({"platform": platform, "ray_data_llm": peer}, reps)
    finally:
        ray.shutdown()
        engine.close()
    rates = throughput_ratio(timings["platform"], timings["ray_data_llm"], n)
    with_startup = timings["ray_data_llm"]["median_s"] / (timings["platform"]["median_s"] + startup_s)
    steps = spans[-1]
    return {
        "model": MODEL, "examples": n, "max_tokens": max_tokens, "strategy": cfg.strategy,
        "revisions_per_round": cfg.revisions_per_round, "max_rounds": cfg.max_rounds,
        "processors": len(chain_steps(cfg)), "ratio": rates["ratio"], "ratio_with_startup": round(with_startup, 3),
        "platform": {"examples_per_s": rates["fast_per_s"], "wall_s": timings["platform"]["times_s"],
                     "startup_s": round(startup_s, 2)},
        "ray_data_llm": {"examples_per_s": rates["slow_per_s"], "wall_s": timings["ray_data_llm"]["times_s"],
                         "engine_starts": len(steps), "steps": chain_time(steps)},
        "same_outputs": timings["platform"]["result"] == timings["ray_data_llm"]["result"],
    }


def run_worker(scale: float, reps: int) -> dict[str, Any]:
    """The comparison in a worker of the vLLM environment, and the distill suite's vLLM figures
    (median of 3 runs in one process) with the platform's share of their ceiling; or why skipped."""
    if missing := engine_suite.vllm_missing():
        return missing
    from selfrevision.models.tiny import resolve_model_path

    path = resolve_model_path(MODEL)
    n = max(2, round(distill_suite.EXAMPLES * scale))
    max_tokens = max(4, round(distill_suite.MAX_TOKENS * min(scale, 1.0)))
    command = [str(engine_suite.vllm_python()), "-m", "benchmarks.peers_vllm", "--model", path,
               "--examples", str(n), "--max-tokens", str(max_tokens), "--reps", str(reps)]
    report = engine_suite.run_worker(command)
    report["distill_vllm"] = ceiling_figures(distill_suite.run_vllm_worker(path, n, max_tokens, 3))
    report["ceiling_share"] = report["distill_vllm"]["ceiling_share"]
    return report


def ceiling_figures(distill_vllm: dict[str, Any]) -> dict[str, Any]:
    """The distill suite's vLLM figures the peers suite reports: the ratio, its ceiling, the share
    of it reached, and where the platform's time went in its median run (by wall time): inside
    vLLM's steps, adding requests between them (vLLM's own prompt rendering and image processing,
    in the same process) and the rest (the stepping thread waiting for a request to add)."""
    steps = distill_vllm.get("engine_steps", {})
    limit = steps.get("ratio_ceiling")
    figures = {key: distill_vllm.get(key) for key in ("ratio", "same_outputs", "platform_s", "reference_s")}
    figures |= {"ratio_ceiling": limit, "ceiling_share": round(distill_vllm["ratio"] / limit, 4) if limit else None}
    if steps:
        walls = distill_vllm["platform_s"]
        run = sorted(range(len(walls)), key=walls.__getitem__)[len(walls) // 2]
        wall, busy, adding = walls[run], steps["platform_busy_s"][run], steps["platform_adding_s"][run]
        figures["platform_time_s"] = {"wall": round(wall, 3), "in_steps": round(busy, 3),
                                      "adding_requests": round(adding, 3), "rest": round(wall - busy - adding, 3)}
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The peers suite's vLLM worker: prints one JSON line.")
    parser.add_argument("--model", required=True, help="checkpoint folder (both contenders load it)")
    parser.add_argument("--examples", type=int, required=True)
    parser.add_argument("--max-tokens", type=int, required=True)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--revisions-per-round", type=int, default=None, help="M (default: the distill suite's)")
    args = parser.parse_args(argv)
    print(json.dumps(compare(args.model, args.examples, args.max_tokens, args.reps, args.revisions_per_round)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
