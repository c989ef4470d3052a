"""Evaluate plans: ``python jobs/evaluate.py [suite] [key=value ...]`` (also via ``ray job submit``).

``python jobs/evaluate.py input=<distill run dir>`` judges each model's final plan against its p0
with the pairwise LLM judge and writes results.json / results.csv / table1.md / imp.png into
``<output_dir>/<run_name>/``. ``python jobs/evaluate.py agreement agreement.human=[...]
agreement.model=[...]`` (the same as ``suite=agreement``) measures judge reliability. Defaults:
``conf/evaluate.yaml``; suites: ``selfrevision.evaluate.suites``.
"""

from __future__ import annotations

import sys

from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.evaluate.suites import SUITES, run_evaluation
from selfrevision.runtime import HELP_WORDS, run_job


def main(argv: list[str]) -> int:
    # A bare suite name is shorthand for suite=<name> (but `--help judge` asks for the judge section).
    args = [f"suite={a}" if a in SUITES and (i == 0 or argv[i - 1] not in HELP_WORDS) else a
            for i, a in enumerate(argv)]
    return run_job("evaluate", EvaluateConfig, run_evaluation, args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
