"""SelfReVision: self-critical distillation of vision-language models into robot planners.

The library is organised by concern; the job packages sit on the shared layers below them. Every
job (distill, prepare, train, evaluate) is found by the same names: its schema in
``selfrevision/<job>/config.py`` (``conf/<job>.yaml``), what it writes (parquet schemas, column
and file names) in ``selfrevision/<job>/records.py``, its driver in ``pipelines/<job>_job.py``
(beside ``pipelines/<job>.py``, its Ray Data / Ray Train builder) and its entry ``jobs/<job>.py``.

Job packages:

- ``distill``   the Criticize-Revise-Verify loop, its ablations and baselines, the batched runner.
- ``prepare``   images -> checks -> the VLM quality filter -> generated (image, request) pairs.
- ``train``     distilled plans -> SFT examples, the Ray Train worker, checkpoints and their metadata.
- ``evaluate``  the pairwise and rubric judge, plan sources, win rates, judge agreement, path traces.
- ``sim``       the pybullet block world, code policies and the embodied suite's scoring.
- ``report``    ``report.html`` for every job's run directory.

Shared layers:

- ``engines``   one interface for batched multimodal chat generation and choice scoring.
- ``prompts``   the paper's prompt templates (versioned) and tolerant parsers for model output.
- ``data``      demo data, input readers and safe image loading.
- ``io``        atomic writes, exactly-once parquet shards, object-store file systems.
- ``models``    tiny random-weight models of real architectures for tests and the demo.
- ``config``    YAML configs with ``key=value`` overrides, validated by pydantic schemas.
- ``runtime``   the contract every job in ``jobs/`` follows (run directory, config, summary, exit codes).
- ``preflight`` checks every job runs before it starts Ray (keys, model paths, inputs, resources).
- ``progress``  progress lines and bars; ``tracking`` W&B behind a small interface.
- ``errors``, ``paths``, ``stats``  leaf modules: the config error, the project's paths, agreement statistics.
"""

__version__ = "0.1.0"
