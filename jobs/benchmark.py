"""Benchmarks: ``python jobs/benchmark.py [suite ...] [output=FILE] [scale=1.0] [reps=3]``.

Runs the named suites (default: all of them), prints one table and writes a JSON file with every
figure, the machine, the package versions and the arguments. See ``benchmarks``.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

from benchmarks import SUITES
from benchmarks.harness import machine_info
from selfrevision.io.atomic import write_json_atomic


def _flat(prefix: str, value, rows: list[tuple[str, str]]) -> None:
    if isinstance(value, dict):
        for key, sub in value.items():
            _flat(f"{prefix}.{key}" if prefix else key, sub, rows)
    elif not isinstance(value, list):
        rows.append((prefix, str(value)))


def main(argv: list[str]) -> int:
    suites = [a for a in argv if "=" not in a]
    options = dict(a.split("=", 1) for a in argv if "=" in a)
    unknown = [s for s in suites if s not in SUITES]
    unknown += [k for k in options if k not in ("output", "scale", "reps")]
    if unknown:
        print(f"benchmark: unknown suite or option {unknown}; suites: {', '.join(SUITES)}; "
              "options: output=FILE scale=FLOAT reps=INT", file=sys.stderr)
        return 2
    scale, reps = float(options.get("scale", 1.0)), int(options.get("reps", 3))
    output = Path(options.get("output", "runs/benchmark.json"))
    # Every suite by default: the gpu suite reports {"skipped": "no GPU"} where CUDA is absent.
    report = {"machine": machine_info(), "config": {"suites": suites or list(SUITES), "scale": scale,
                                                    "reps": reps}, "suites": {}}
    for suite in suites or SUITES:
        module = importlib.import_module(f"benchmarks.{suite}")
        print(f"benchmark: running {suite} ...", file=sys.stderr, flush=True)
        report["suites"][suite] = module.run(scale=scale, reps=reps)
    rows: list[tuple[str, str]] = []
    _flat("", report["suites"], rows)
    width = max((len(k) for k, _ in rows), default=10)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    write_json_atomic(output, report)
    print(json.dumps({"output": str(output)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
