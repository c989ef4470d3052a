"""The embodied evaluation: a pybullet tabletop block world for the paper's block-building suite.

Modules, from the world up:

- :mod:`~selfrevision.sim.config` — settings (``conf/embodied.yaml``);
- :mod:`~selfrevision.sim.world` — the simulator, camera and coordinate conventions;
- :mod:`~selfrevision.sim.scenes` — seeded scenes and the cases (scenes x goals);
- :mod:`~selfrevision.sim.goals`, :mod:`~selfrevision.sim.scoring`,
  :mod:`~selfrevision.sim.assignment` — goal templates and automatic success;
- :mod:`~selfrevision.sim.block_plans` — plans in the published block format;
- :mod:`~selfrevision.sim.code_policy`, :mod:`~selfrevision.sim.sandbox` — code as policies;
- :mod:`~selfrevision.sim.evaluation` — running cases (:func:`~selfrevision.sim.evaluation.run_cases`);
- :mod:`~selfrevision.sim.traces` — HAMSTER-style path traces;
- :mod:`~selfrevision.sim.report` — Table 4 (block success), trace table, gallery and human labels.

Nothing is imported here, so reading the settings does not load pybullet.
"""
