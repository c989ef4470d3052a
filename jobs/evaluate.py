"""Evaluate plans: ``python jobs/evaluate.py [suite] [key=value ...]`` (also via ``ray job submit``).

``python jobs/evaluate.py input=<distill run dir>`` judges each model's final plan against its p0
with the pairwise LLM judge and writes results.json / results.csv / table1.md / imp.png into
``<output_dir>/<run_name>/``. ``python jobs/evaluate.py agreement agreement.human=[...]
agreement.model=[...]`` (the same as ``suite=agreement``) measures judge reliability. Defaults:
``conf/evaluate.yaml``; suites: ``pipelines.evaluate_job.SUITES``.
"""

import sys

from pipelines.evaluate_job import run_evaluation, suite_shorthand
from selfrevision.evaluate.config import EvaluateConfig
from selfrevision.runtime import run_job

if __name__ == "__main__":
    sys.exit(run_job("evaluate", EvaluateConfig, run_evaluation, suite_shorthand(sys.argv[1:])))
