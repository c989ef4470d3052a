"""Seeded initial scenes and the suite's cases (scenes x goals).

A scene is drawn from its seed alone: which colours (unique within the scene, at least four of
them rainbow colours so a rainbow can be built), where the blocks stand (apart from each other
and the mat's edge) and how they are turned. The paper's set is 8 scenes (4 with 6 blocks, 4
with 8) x 14 goals = 112 cases.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from selfrevision.sim.config import PALETTE, EmbodiedConfig, SceneSpec, WorldSettings
from selfrevision.sim.goals import GOALS, RAINBOW_ORDER, Goal
from selfrevision.sim.world import BlockSpec

_MIN_RAINBOW = 4


def scene_blocks(spec: SceneSpec, world: WorldSettings) -> list[BlockSpec]:
    """The blocks of ``spec``, a pure function of its seed and the world's sizes."""
    if spec.n_blocks > len(PALETTE):
        raise ValueError(f"scene {spec.name!r}: at most {len(PALETTE)} blocks (one per colour)")
    rng = np.random.default_rng(spec.seed)
    names = list(PALETTE)
    colours = list(spec.colours or ())
    while not colours:
        drawn = [names[i] for i in rng.permutation(len(names))[: spec.n_blocks]]
        if sum(c in RAINBOW_ORDER for c in drawn) >= min(_MIN_RAINBOW, spec.n_blocks):
            colours = drawn
    block = world.block_size_m / world.mat_size_m  # a block's size in normalized units
    margin, gap = block, world.min_block_gap * block
    placed: list[np.ndarray] = []
    for attempt in range(10_000):
        candidate = rng.uniform(margin, 1 - margin, 2)
        if all(np.linalg.norm(candidate - q) >= gap for q in placed):
            placed.append(candidate)
            if len(placed) == spec.n_blocks:
                break
    else:
        raise ValueError(f"scene {spec.name!r}: {spec.n_blocks} blocks do not fit with gap {world.min_block_gap}")
    yaws = rng.uniform(0, math.pi / 2, spec.n_blocks)
    return [BlockSpec(f"{c} block", c, PALETTE[c], round(float(q[0]), 4), round(float(q[1]), 4), float(yaw))
            for c, q, yaw in zip(colours, placed, yaws)]


def items_text(names: list[str]) -> str:
    """``"red block, blue block, and green block"``, as the published case table lists objects."""
    if len(names) <= 2:
        return " and ".join(names)
    return ", ".join(names[:-1]) + ", and " + names[-1]


@dataclass(frozen=True)
class Case:
    """One evaluation case: a goal to build from an initial scene."""

    scene: SceneSpec
    goal: Goal
    blocks: tuple[BlockSpec, ...]

    @property
    def case_id(self) -> str:
        return f"{self.scene.name}/{self.goal.slug}"

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    @property
    def block_names(self) -> list[str]:
        return [b.name for b in self.blocks]

    @property
    def user_input(self) -> str:
        return self.goal.text

    @property
    def items(self) -> str:
        return items_text(self.block_names)


def build_cases(config: EmbodiedConfig) -> list[Case]:
    """Every configured scene with every configured goal, scene by scene."""
    goals = [GOALS[g] for g in (config.goals or GOALS)]
    cases = []
    for spec in config.scenes:
        blocks = tuple(scene_blocks(spec, config.world))
        cases.extend(Case(spec, goal, blocks) for goal in goals)
    return cases


def write_case_table(cases: list[Case], image_paths: dict[str, str], path: str | Path) -> Path:
    """The cases as a CSV like the published ``block_eval.csv`` (User_Input, Image_Path, items),
    plus the case id and block count, for the plan-generation step."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["case_id", "User_Input", "Image_Path", "items", "n_blocks"])
        for case in cases:
            writer.writerow([case.case_id, case.user_input, image_paths[case.scene.name], case.items, case.n_blocks])
    return path
