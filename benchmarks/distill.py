"""Benchmark of the distill loop: the platform's asynchronous runner against the reference style.

Both contenders run the same strategy (Criticize-Revise-Verify) on the same examples through the
same engine object, alternately, ``reps`` times:

- ``platform``: :func:`~selfrevision.distill.run_examples`, all examples in flight at once, each
  moving on as soon as its own replies arrive (the engine batches the calls waiting together),
  each example's image preprocessed (and vision-encoded) once;
- ``reference``: :func:`~benchmarks.reference_runners.run_examples_one_by_one`, the published code's
  execution: one example at a time, one sequence per engine call, the image re-processed (and
  re-encoded by the vision tower) for every call.

Every call is greedy (loop temperature 0), so both must give the same plans; ``same_outputs``
compares every trace step's output and verdict. Random weights emit no plan structure, so every
attempt would end at its empty critique; :class:`StructuredReplies` wraps each real reply in plan
tags so critique, revise and verify all run. A wrapped verify reply does not start with a verdict
and the random text in it in practice names none, so it reads as "no": every example runs all its
attempts (1 + 3*M*R calls, 7 with the suite's M=2, R=1), the loop's longest path.

Torch runs with the thread count Ray gives a model actor (``ModelConfig.num_cpus``, 1 by default),
so the figures are those of one DistillWorker replica.

The platform's production engine is vLLM (continuous batching, prefix caching). Where its
environment exists (``.venv-vllm``, see :mod:`benchmarks.engines`), the suite also runs
the comparison with the platform's loop on vLLM and the reference style on transformers, both in
one worker process of that environment on the same checkpoint (greedy vLLM and transformers give
the same tokens, so ``same_outputs`` still holds), and reports it under ``vllm``, with
``engine_steps``: how busy the platform kept vLLM (requests per step, over the run and its steady
state) and ``ratio_ceiling``, the reference's time over the time spent inside vLLM's steps, which
no scheduling of the loop can beat on that engine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from PIL import Image, ImageDraw

from benchmarks import engines as engine_suite
from benchmarks.harness import alternate, throughput_ratio
from benchmarks.reference_runners import run_examples_one_by_one
from selfrevision.config.schema import ModelConfig
from selfrevision.distill import DistillStats, LoopConfig, LoopExample, LoopResult, run_examples
from selfrevision.engines import ChatRequest, DelegatingEngine, Engine, Generation, build_engine
from selfrevision.models.tiny import resolve_model_path

MODEL = "tiny:qwen2_5_vl"
EXAMPLES = 16
MAX_TOKENS = 64
TARGET_RATIO = 8.0
REQUESTS = (
    "Put the {colour} cup in the sink.",
    "Clear the table and stack the {colour} plates on the shelf.",
    "Bring me the {colour} book from the counter, then close the drawer.",
    "Wipe the table next to the {colour} bowl.",
    "Water the plant by the window and move the {colour} vase to the left.",
    "Pick up the {colour} block and place it in the basket.",
)
COLOURS = ((200, 40, 40), (40, 160, 60), (40, 60, 200), (220, 200, 30), (150, 40, 150), (240, 130, 20))
COLOUR_NAMES = ("red", "green", "blue", "yellow", "purple", "orange")


def scene(index: int, size: tuple[int, int] = (320, 240)) -> Image.Image:
    """A table top with one to three coloured blocks, different for every index."""
    width, height = size
    image = Image.new("RGB", size, (235 - index % 7 * 9, 230, 220 - index % 5 * 11))
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, height * 2 // 3, width, height], fill=(120 - index % 4 * 20, 80, 40))
    blocks = 1 + index % 3
    for b in range(blocks):
        x = (b + 1) * width // (blocks + 1) + index % 11
        draw.rectangle([x - width // 12, height // 2, x + width // 12, height * 2 // 3],
                       fill=COLOURS[(index + b) % len(COLOURS)])
    return image


def request(index: int) -> str:
    """The user request of example ``index`` (six shapes, of different lengths)."""
    return REQUESTS[index % len(REQUESTS)].format(colour=COLOUR_NAMES[index % len(COLOUR_NAMES)])


def examples(n: int, size: tuple[int, int] = (320, 240)) -> list[LoopExample]:
    """``n`` planning problems: distinct scenes, requests of different lengths."""
    return [LoopExample(f"bench-{i}", scene(i, size), request(i)) for i in range(n)]


def loop_config(max_tokens: int, max_active: int, **overrides: Any) -> LoopConfig:
    """Greedy Criticize-Revise-Verify: M=2 attempts in one round, the default (generated) verify."""
    settings = {"strategy": "crv", "temperature": 0.0, "max_tokens": max_tokens, "revisions_per_round": 2,
                "max_rounds": 1, "max_active": max_active}
    return LoopConfig(**(settings | overrides))


class StructuredReplies(DelegatingEngine):
    """Every real reply wrapped as a one-step plan, so a random-weight model drives every stage.

    The plan names the prompt's real token count, so plans differ between examples and stages and
    later prompts differ in length as real ones do. Generation, batching and scoring stay the
    wrapped engine's; the wrapping itself is string formatting.
    """

    def __init__(self, engine: Engine) -> None:
        super().__init__(engine)
        self.name = f"structured-{engine.name}"

    @staticmethod
    def _wrap(generation: Generation) -> Generation:
        if generation.finish_reason != "error":
            generation.text = f"<plan>1. step {generation.prompt_tokens}{generation.text}</plan>"
        return generation

    def generate(self, requests: Sequence[ChatRequest]) -> list[Generation]:
        return [self._wrap(g) for g in self.engine.generate(requests)]

    async def generate_async(self, request: ChatRequest) -> Generation:
        return self._wrap(await self.engine.generate_async(request))


@contextlib.contextmanager
def actor_threads(model: ModelConfig) -> Iterator[int]:
    """Torch's intra-op threads as Ray sets them for a model actor (``floor(num_cpus)``, at least 1)."""
    before = torch.get_num_threads()
    threads = max(1, int(model.num_cpus)) if not torch.cuda.is_available() else before
    torch.set_num_threads(threads)
    try:
        yield threads
    finally:
        torch.set_num_threads(before)


def processed_images(engine: Engine, *, clear: bool = False) -> int:
    """How many images ``engine`` has preprocessed so far (0 for engines without an image cache);
    ``clear`` first empties its cache, so a run starts cold, as a job does, instead of reusing the
    images an earlier run processed and encoded."""
    images = getattr(engine, "images", None)
    if images is None:
        return 0
    if clear:
        images.clear()
    return images.processed


def trace_signature(results: Sequence[LoopResult]) -> dict[str, tuple]:
    """What greedy decoding fixes for each example: its plans and every step's output and verdict."""
    return {
        r.example_id: (r.error, r.p0, r.final_plan, r.rounds,
                       tuple((s.stage, s.output, s.completion_tokens, s.verdict) for s in r.trace))
        for r in results
    }


def steady_end(n: int, max_active: int) -> int:
    """How many results a run of ``n`` examples, ``max_active`` at a time, has yielded when its steady
    state ends: the first example to finish after the last one was admitted (from then on fewer are
    in flight, the ramp-down of a finite input)."""
    return max(1, n - max_active + 1)


def engine_steps(engine: Engine, results: Iterator[LoopResult], n: int, max_active: int,
                 into: dict[str, list]) -> list[LoopResult]:
    """Drain ``results``; where ``engine`` reports its steps (vLLM), append to ``into`` how it was
    kept busy over the whole run and over its steady state (:func:`steady_end`)."""
    if not hasattr(engine, "step_stats"):
        return list(results)
    before, steady, out = engine.step_stats(), None, []
    for result in results:
        out.append(result)
        if len(out) == steady_end(n, max_active):
            steady = engine.step_stats() - before
    whole = engine.step_stats() - before
    into["whole"].append(whole.summary())
    into["steady"].append((steady or whole).summary())
    return out


def compare_loops(engine: Engine, items: Sequence[LoopExample], cfg: LoopConfig, reps: int,
                  reference_engine: Engine | None = None) -> dict[str, Any]:
    """Examples/s of the platform's loop on ``engine`` and the reference style (on
    ``reference_engine``, by default the same one), alternating; same-output check. On vLLM also
    how busy the platform kept it: its steps, the time inside them and the sequences per step."""
    engines = {"platform": engine, "reference": reference_engine or engine}
    counts: dict[str, list[int]] = {"platform": [], "reference": []}
    cpu: dict[str, list[float]] = {"platform": [], "reference": []}
    steps: dict[str, list] = {"whole": [], "steady": []}

    def contender(name: str, runner):
        structured = StructuredReplies(engines[name])

        def go() -> list[LoopResult]:
            if hasattr(engines[name], "reset_prefix_cache"):
                engines[name].reset_prefix_cache()  # every repetition starts cold, as a job does
            before = processed_images(engines[name], clear=True)
            start = time.process_time()
            results = runner(structured, items, cfg)
            if name == "platform":
                results = engine_steps(engines[name], results, len(items), cfg.max_active, steps)
            results = list(results)
            cpu[name].append(time.process_time() - start)
            counts[name].append(processed_images(engines[name]) - before)
            return results
        return go

    timings = alternate({"platform": contender("platform", run_examples),
                         "reference": contender("reference", run_examples_one_by_one)}, reps)
    platform, reference = timings["platform"]["result"], timings["reference"]["result"]
    totals = DistillStats.of_results(platform)
    stages: dict[str, int] = {}
    for result in platform:
        for step in result.trace:
            stages[step.stage] = stages.get(step.stage, 0) + 1
    figures = {
        **throughput_ratio(timings["platform"], timings["reference"], len(items)),
        # CPU seconds of this process: unlike wall time, barely moved by other processes' load.
        "cpu_ratio": round(statistics.median(cpu["reference"]) / statistics.median(cpu["platform"]), 3),
        "same_outputs": trace_signature(platform) == trace_signature(reference),
        "errors": totals.errors + DistillStats.of_results(reference).errors,
        "examples": len(items),
        "calls": totals.calls,
        "calls_by_stage": stages,
        "accepted": totals.improved,
        "completion_tokens": totals.completion_tokens,
        "images_processed_per_run": {name: c[-1] if c else 0 for name, c in counts.items()},
        "platform_s": timings["platform"]["times_s"],
        "reference_s": timings["reference"]["times_s"],
        "platform_cpu_s": [round(x, 3) for x in cpu["platform"]],
        "reference_cpu_s": [round(x, 3) for x in cpu["reference"]],
    }
    if steps["whole"]:
        busy = statistics.median(s["busy_s"] for s in steps["whole"])
        figures["engine_steps"] = {
            "whole": steps["whole"][-1], "steady": steps["steady"][-1],
            "platform_busy_s": [s["busy_s"] for s in steps["whole"]],
            # Between steps: vLLM rendering and entering the requests (its image processing among it).
            "platform_adding_s": [s["adding_s"] for s in steps["whole"]],
            # The platform's wall time can never drop below the engine's own time in its steps:
            # however it is scheduled, this loop on this engine stays under this ratio.
            "ratio_ceiling": round(timings["reference"]["median_s"] / busy, 3),
        }
    return figures


def vllm_comparison(path: str, n: int, max_tokens: int, reps: int) -> dict[str, Any]:
    """The comparison with the platform on vLLM and the reference on transformers (in the worker)."""
    cfg = loop_config(max_tokens, max_active=n)
    reference_model = engine_suite.model_config("transformers", path)
    with actor_threads(reference_model), build_engine(engine_suite.model_config("vllm", path)) as engine, \
            build_engine(reference_model) as reference:
        list(run_examples(engine, examples(1), cfg))  # vLLM's first call initialises its kernels: untimed
        return compare_loops(engine, examples(n), cfg, reps, reference_engine=reference)


def run_vllm_worker(path: str, n: int, max_tokens: int, reps: int) -> dict[str, Any]:
    """:func:`vllm_comparison` in a worker of the vLLM environment, or why it was skipped."""
    if missing := engine_suite.vllm_missing():
        return missing
    command = [str(engine_suite.vllm_python()), "-m", "benchmarks.distill", "--model", path,
               "--examples", str(n), "--max-tokens", str(max_tokens), "--reps", str(reps)]
    return engine_suite.run_worker(command)


def run(scale: float = 1.0, reps: int = 3) -> dict[str, Any]:
    n = max(2, round(EXAMPLES * scale))
    model = ModelConfig(path=MODEL, batch_size=n)
    cfg = loop_config(max(4, round(MAX_TOKENS * min(scale, 1.0))), max_active=n)
    load_before = os.getloadavg()[0]
    with actor_threads(model) as threads, build_engine(model) as engine:
        figures = compare_loops(engine, examples(n), cfg, reps)
    on_vllm = run_vllm_worker(resolve_model_path(MODEL), n, cfg.max_tokens, reps)
    ratios = [f["ratio"] for f in (figures, on_vllm) if f.get("same_outputs")]
    return {
        **figures,
        "vllm": on_vllm,
        "target_ratio": TARGET_RATIO,
        # Met when the platform on either engine reaches the target with the reference's outputs.
        "meets_target": bool(ratios and max(ratios) >= TARGET_RATIO),
        "config": {"model": MODEL, "strategy": cfg.strategy, "max_tokens": cfg.max_tokens,
                   "revisions_per_round": cfg.revisions_per_round, "max_rounds": cfg.max_rounds,
                   "verify": cfg.verify.mode, "batch_size": model.batch_size, "max_active": cfg.max_active,
                   "torch_threads": threads, "reps": reps},
        "load_average_1min": {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The distill suite's vLLM worker: prints one JSON line.")
    parser.add_argument("--model", required=True, help="checkpoint folder (both engines load the same one)")
    parser.add_argument("--examples", type=int, required=True)
    parser.add_argument("--max-tokens", type=int, required=True)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args(argv)
    print(json.dumps(vllm_comparison(args.model, args.examples, args.max_tokens, args.reps)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
