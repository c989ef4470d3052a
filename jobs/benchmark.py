"""Benchmarks: ``python jobs/benchmark.py [suite[.part] ...] [output=FILE] [scale=1.0] [reps=3]``.

Runs the named suites (default: all of them), prints one table and writes a JSON file with every
figure, the machine, the package versions and the arguments. A suite with parts (its module's
``PARTS``, e.g. ``peers``) runs the ones named as ``suite.part`` (all when named alone). The file is
rewritten as each suite, or each part, finishes, so a run stopped midway keeps what it measured.
See ``benchmarks``.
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


def _selection(names: list[str]) -> tuple[dict[str, tuple[str, ...] | None], list[str]]:
    """Each suite named with the parts named for it (``None``: all of them), and the names that are
    no suite or part."""
    chosen: dict[str, tuple[str, ...] | None] = {}
    unknown = []
    for name in names:
        suite, _, part = name.partition(".")
        if suite not in SUITES:
            unknown.append(name)
        elif not part:
            chosen[suite] = None
        elif part not in getattr(importlib.import_module(f"benchmarks.{suite}"), "PARTS", ()):
            unknown.append(name)
        elif chosen.get(suite, ()) is not None:  # unless the whole suite is already chosen
            chosen[suite] = (*chosen.get(suite, ()), part)
    return chosen, unknown


def main(argv: list[str]) -> int:
    options = dict(a.split("=", 1) for a in argv if "=" in a)
    # Every suite by default: the gpu suite reports {"skipped": "no GPU"} where CUDA is absent.
    names = [a for a in argv if "=" not in a] or list(SUITES)
    chosen, unknown = _selection(names)
    unknown += [k for k in options if k not in ("output", "scale", "reps")]
    if unknown:
        print(f"benchmark: unknown suite, part or option {unknown}; suites: {', '.join(SUITES)} "
              "(peers.<part> for one part); options: output=FILE scale=FLOAT reps=INT", file=sys.stderr)
        return 2
    scale, reps = float(options.get("scale", 1.0)), int(options.get("reps", 3))
    output = Path(options.get("output", "runs/benchmark.json"))
    report = {"machine": machine_info(), "config": {"suites": names, "scale": scale, "reps": reps}, "suites": {}}
    for suite, parts in chosen.items():
        module = importlib.import_module(f"benchmarks.{suite}")
        print(f"benchmark: running {suite} ...", file=sys.stderr, flush=True)

        def save(figures: dict, suite: str = suite) -> None:
            report["suites"][suite] = figures
            write_json_atomic(output, report)

        if hasattr(module, "PARTS"):
            save(module.run(scale=scale, reps=reps, parts=parts or module.PARTS, save=save))
        else:
            save(module.run(scale=scale, reps=reps))
    rows: list[tuple[str, str]] = []
    _flat("", report["suites"], rows)
    width = max((len(k) for k, _ in rows), default=10)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    print(json.dumps({"output": str(output)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
