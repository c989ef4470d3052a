"""Benchmark suites run by ``jobs/benchmark.py``.

Each suite is a module ``benchmarks.<suite>`` with a function
``run(scale: float, reps: int) -> dict`` returning JSON-ready figures; ``scale=1`` is the full size,
tests call it with a small scale so the harness cannot rot. A suite made of separate parts names
them in ``PARTS``; its ``run`` also takes ``parts`` (those to run, in order) and ``save`` (called
with the report so far after each part, so a long run keeps what it measured). Side-by-side comparisons use
:func:`benchmarks.harness.alternate` so both contenders see the same machine state.
"""

SUITES = ("distill", "efficiency", "engines", "prepare", "batch", "overhead", "export", "latency", "peers", "gpu")
