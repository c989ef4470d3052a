"""Agreement statistics between raters: observed agreement, Brennan-Prediger, Cohen's kappa,
full consensus.

A leaf module (standard library only): the judge-agreement suite (``evaluate.agreement``), the
path-trace study (``evaluate.traces``) and the block-world report (``sim.report``) all compare
raters, so the statistics sit below every job package instead of inside one of them.
A rater's labels are a mapping from item id to label; only items both raters labelled count.
"""

from __future__ import annotations

from collections.abc import Sequence


def observed_agreement(a: dict[str, str], b: dict[str, str]) -> tuple[float | None, int]:
    """Share of commonly rated items with the same label, and the number of such items."""
    common = [k for k in a if k in b]
    if not common:
        return None, 0
    return sum(a[k] == b[k] for k in common) / len(common), len(common)


def brennan_prediger(a: dict[str, str], b: dict[str, str], categories: int = 3) -> float | None:
    p_o, _ = observed_agreement(a, b)
    chance = 1.0 / categories
    return None if p_o is None else (p_o - chance) / (1.0 - chance)


def cohen_kappa(a: dict[str, str], b: dict[str, str]) -> float | None:
    """``None`` when undefined (no common items, or both raters always gave one same label)."""
    common = [k for k in a if k in b]
    if not common:
        return None
    n = len(common)
    p_o = sum(a[k] == b[k] for k in common) / n
    labels = {a[k] for k in common} | {b[k] for k in common}
    p_e = sum(
        (sum(a[k] == lab for k in common) / n) * (sum(b[k] == lab for k in common) / n) for lab in labels
    )
    return None if p_e >= 1.0 else (p_o - p_e) / (1.0 - p_e)


def full_consensus(ratings: Sequence[dict[str, str]]) -> tuple[float | None, int]:
    """Share of the items rated by every rater on which all gave the same label."""
    if not ratings:
        return None, 0
    common = [k for k in ratings[0] if all(k in r for r in ratings[1:])]
    if not common:
        return None, 0
    return sum(len({r[k] for r in ratings}) == 1 for k in common) / len(common), len(common)
