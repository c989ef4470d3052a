"""Plans in the published block format, e.g. ``Move the red block to (.4,.1)``.

Coordinates are normalized table coordinates (see :mod:`selfrevision.sim.world`). Models write
this format loosely, so the parser accepts: a ``<layout>...</layout><plan>...</plan>`` wrapper
(only the plan part is executed), any numbering ("1.", "2)", "Step 3:", "-") or none, several
steps on one line, any case, "0.4" or ".4", spaces inside the brackets, square brackets, any
verb ("move", "place", "put", "pick up ... and place it at"), and "grey"/"violet" for gray/purple.
A step is one block name and the first coordinate pair after it; text without both is reported
as skipped, not executed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from selfrevision.sim.scenes import Case
from selfrevision.sim.scoring import on_template_layout

_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)"
_COORD = re.compile(rf"[(\[]\s*({_NUMBER})\s*,\s*({_NUMBER})\s*[)\]]")
_BLOCK = re.compile(r"\b([a-z]+)[\s-]+(?:block|cube)\b", re.IGNORECASE)
# A step number starts a line or follows the end of the previous step ("... (.4,.1). 2. Move").
_STEP_START = re.compile(r"(?:^|(?<=[.;!?)\]])\s+)(?:step\s*\d+\s*[:.)-]|\d+\s*[.):]|[-*\u2022])\s+",
                         re.IGNORECASE)
_SYNONYMS = {"grey": "gray", "violet": "purple"}
_ARTICLES = {"the", "a", "an", "this", "that", "each", "every", "one"}


@dataclass(frozen=True)
class MoveAction:
    """Move ``block`` (``"red block"``) so that its centre is at normalized ``(u, v)``."""

    block: str
    u: float
    v: float
    text: str


@dataclass
class ParsedPlan:
    actions: list[MoveAction] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def plan_section(text: str) -> str:
    """The part of a model's answer that holds the steps."""
    lower = text.lower()
    start = lower.find("<plan>")
    if start >= 0:
        end = lower.rfind("</plan>")
        return text[start + len("<plan>"): end if end > start else len(text)]
    return re.sub(r"<layout>.*?(</layout>|$)", "", text, flags=re.IGNORECASE | re.DOTALL)


def block_plan_steps(text: str) -> list[str]:
    """The plan's steps as separate strings (numbering removed)."""
    chunks = []
    for line in plan_section(text).splitlines():
        parts = _STEP_START.split(line.strip())
        chunks.extend(p.strip() for p in parts if p.strip())
    return chunks


def block_mentions(text: str) -> list[str]:
    """The block names a text mentions, in order (``"the Grey cube"`` -> ``"gray block"``)."""
    names = []
    for match in _BLOCK.finditer(text):
        word = match.group(1).lower()
        if word not in _ARTICLES:
            names.append(f"{_SYNONYMS.get(word, word)} block")
    return names


def find_coordinate(text: str) -> tuple[float, float, int] | None:
    """The first ``(u, v)`` pair in a text and where it starts."""
    match = _COORD.search(text)
    return (float(match.group(1)), float(match.group(2)), match.start()) if match else None


def parse_block_plan(text: str) -> ParsedPlan:
    """The move actions of a plan, in order, and the steps that could not be read."""
    plan = ParsedPlan()
    for step in block_plan_steps(text):
        coord = find_coordinate(step)
        blocks = block_mentions(step[: coord[2]]) if coord else []
        if not blocks:
            if coord or block_mentions(step):
                plan.skipped.append(step)
            continue
        plan.actions.append(MoveAction(blocks[0], coord[0], coord[1], step))
    return plan


def format_block_plan(moves: list[tuple[str, tuple[float, float]]], layout: dict | None = None) -> str:
    """A plan in the published format, with an optional ``<layout>`` part."""
    lines = [f"{i}. Move the {name} to ({u:.2f}, {v:.2f})" for i, (name, (u, v)) in enumerate(moves, 1)]
    head = ""
    if layout:
        head = "<layout>\n" + "\n".join(f"{n}: ({u:.2f}, {v:.2f})" for n, (u, v) in layout.items()) + "\n</layout>\n"
    return head + "<plan>\n" + "\n".join(lines) + "\n</plan>"


def reference_plan(case: Case, block_fraction: float, size: float = 0.6) -> str:
    """A correct plan for ``case``: every block onto the goal's template, in a safe order.

    ``block_fraction`` is a block's size in normalized units. A move waits while another block
    that has not moved yet sits on its target; if every remaining move waits, one of the
    blocking blocks is first set aside on the freest spot of the mat.
    """
    targets = on_template_layout(case.goal, case.block_names, size=size)
    current = {b.name: np.array([b.u, b.v]) for b in case.blocks}
    clearance = 1.5 * block_fraction
    pending = {n: np.asarray(t) for n, t in targets.items()}
    moves: list[tuple[str, tuple[float, float]]] = []

    def blockers(name: str) -> list[str]:
        return [m for m in pending if m != name and np.linalg.norm(current[m] - pending[name]) < clearance]

    while pending:
        ready = next((n for n in pending if not blockers(n)), None)
        if ready is not None:
            target = pending.pop(ready)
            if np.linalg.norm(current[ready] - target) > 0.01:
                moves.append((ready, (float(target[0]), float(target[1]))))
            current[ready] = target
            continue
        stuck = blockers(next(iter(pending)))[0]
        spot = _freest_spot([*current.values(), *pending.values()])
        moves.append((stuck, spot))
        current[stuck] = np.asarray(spot)
    return format_block_plan(moves, layout={n: tuple(t) for n, t in targets.items()})


def _freest_spot(occupied: list[np.ndarray]) -> tuple[float, float]:
    grid = np.stack(np.meshgrid(np.linspace(0.06, 0.94, 23), np.linspace(0.06, 0.94, 23)), axis=-1).reshape(-1, 2)
    dist = np.sqrt(((grid[:, None, :] - np.asarray(occupied)[None]) ** 2).sum(axis=2)).min(axis=1)
    best = grid[int(dist.argmax())]
    return float(best[0]), float(best[1])


def scramble_plan(text: str, seed: int = 0) -> str:
    """The same plan with every target replaced by a random spot on the mat (a wrong plan)."""
    rng = np.random.default_rng(seed)

    def random_coord(_: re.Match) -> str:
        u, v = rng.uniform(0.1, 0.9, 2)
        return f"({u:.2f}, {v:.2f})"

    section = plan_section(text)
    return text.replace(section, _COORD.sub(random_coord, section)) if section else text
