"""Data preparation: Places365 (or any image set) -> checked, filtered images -> (image, request) pairs.

Modules, in the order the data flows: :mod:`~selfrevision.prepare.sources` (list candidate images,
paths only), :mod:`~selfrevision.prepare.select` (categories and the seeded per-category sample),
:mod:`~selfrevision.prepare.checks` (cheap CPU checks), :mod:`~selfrevision.prepare.filter` (the VLM
quality filter), :mod:`~selfrevision.prepare.goals` (goal generation; both asked through
:mod:`selfrevision.engines.asker`), with :mod:`~selfrevision.prepare.records` (row and shard
schemas) and :mod:`~selfrevision.prepare.config` (``conf/prepare.yaml``). The Ray Data pipeline is
:mod:`pipelines.prepare`, its driver :mod:`pipelines.prepare_job`.
"""

from selfrevision.prepare.config import PrepareConfig

__all__ = ["PrepareConfig"]
