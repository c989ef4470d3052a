"""GPU benchmark of inference: batched generation tokens/s and the distill loop on real-size models.

Runs :func:`benchmarks.gpu.measure` for each size (random-weight Qwen2.5-VL at the
published dimensions, bf16, built on the GPU on first use): generation tokens/s at batch 1 / 8 / 32
with one image per row, and the distill loop's examples/s against the reference style (one
example at a time, one sequence per call, the image re-encoded for every call). Prints one JSON
line per finished size as it goes (so a run cut short keeps what it measured), then one JSON
object with everything. About 3 minutes for 3B on one H100 (the first build writes ~7 GB);
7B adds about 4.

    python infra/gpu/bench.py                      # Qwen2.5-VL-3B size
    python infra/gpu/bench.py --sizes 3b 7b --out runs/gpu-bench.json
    python infra/gpu/bench.py --engine vllm        # on vLLM, with its occupancy (sequences per step)
    python infra/gpu/bench.py --cpu --sizes tiny --batches 1 2 --max-tokens 4 --loop-examples 2 \\
        --loop-max-tokens 4 --reps 1               # a CPU dry run of the same code
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from benchmarks import gpu

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=list(gpu.SIZES), help="3b, 7b (tiny: for --cpu)")
    parser.add_argument("--batches", nargs="+", type=int, default=list(gpu.BATCHES))
    parser.add_argument("--max-tokens", type=int, default=gpu.MAX_TOKENS, help="new tokens per row")
    parser.add_argument("--image-side", type=int, default=gpu.IMAGE_SIDE)
    parser.add_argument("--loop-examples", type=int, default=gpu.LOOP_EXAMPLES)
    parser.add_argument("--loop-max-tokens", type=int, default=gpu.LOOP_MAX_TOKENS)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--engine", choices=("transformers", "vllm"), default="transformers",
                        help="vllm also measures how full the loop keeps vLLM's batch (occupancy)")
    parser.add_argument("--cpu", action="store_true", help="allow running without a GPU (a dry run)")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)

    import torch

    from benchmarks.harness import machine_info

    if not torch.cuda.is_available() and not args.cpu:
        print("bench: no GPU here (pass --cpu for a dry run on the tiny model)", file=sys.stderr)
        return 2
    started = time.perf_counter()
    report: dict = {"machine": machine_info(), "config": vars(args), "sizes": {}}
    for size in args.sizes:
        result = gpu.measure(size, batches=args.batches, max_tokens=args.max_tokens,
                             image_side=args.image_side, loop_examples=args.loop_examples,
                             loop_max_tokens=args.loop_max_tokens, reps=args.reps, engine=args.engine)
        report["sizes"][size] = result
        print(json.dumps({"size": size, **result}), flush=True)
    report["wall_s"] = round(time.perf_counter() - started, 1)
    text = json.dumps(report, indent=2)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
