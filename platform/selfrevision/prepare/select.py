"""Choose the images to prepare: categories first, then a seeded sample of each category.

The sample is a hash ranking, not a shuffle: every image gets the rank ``hash(seed, image_id)``
and each category keeps its lowest-ranked ``per_category`` images. The result therefore depends
only on the seed and on which images exist — not on listing order, on how many categories are
asked for, or on the file system — so the same config always selects the same images, and
adding images to one category leaves the other categories' selections unchanged. The selection
is ordered by rank across categories, so ``limit=N`` takes a sample spread over all categories.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import yaml

from selfrevision.errors import ConfigError
from selfrevision.prepare.config import SelectConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PaperCategory:
    """One category as the paper names it, and its Places365 folder (``None``: not in Places365)."""

    paper: str
    places365: str | None


def load_paper_categories(path: str | Path) -> list[PaperCategory]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"select.categories_file: {str(path)!r} does not exist")
    data = yaml.safe_load(path.read_text()) or {}
    entries = data.get("categories") if isinstance(data, dict) else None
    if not isinstance(entries, list):
        raise ConfigError(f"{path}: expected a 'categories' list of {{paper: ..., places365: ...}} entries")
    return [PaperCategory(str(e["paper"]), e.get("places365")) for e in entries]


def wanted_categories(
    select: SelectConfig, input_format: str, conf_dir: Path
) -> tuple[list[str] | None, list[str]]:
    """The category folders to keep (``None``: all) and the paper categories that have no folder."""
    choice = select.categories
    if choice == "auto":
        choice = "paper" if input_format == "places365" else "all"
    if choice == "all":
        return None, []
    if isinstance(choice, list):
        return list(dict.fromkeys(choice)), []
    paper = load_paper_categories(conf_dir / select.categories_file)
    unmapped = [c.paper for c in paper if not c.places365]
    if unmapped:
        log.warning("paper categories without a Places365 folder (skipped): %s", ", ".join(unmapped))
    return [c.places365 for c in paper if c.places365], unmapped


def selection_rank(seed: int, image_id: str) -> int:
    """The image's place in the seeded order (64 bits of a keyed hash)."""
    digest = hashlib.blake2b(image_id.encode(), digest_size=8, key=str(seed).encode()).digest()
    return int.from_bytes(digest, "big")


def sample_per_category(candidates: pa.Table, per_category: int | None, seed: int) -> pa.Table:
    """The lowest-ranked ``per_category`` images of each category, ordered by rank."""
    frame = candidates.to_pandas()
    frame = frame.drop_duplicates("image_id")
    frame["rank"] = [selection_rank(seed, i) for i in frame["image_id"]]
    frame["rank"] = frame["rank"].astype("uint64")
    frame = frame.sort_values(["rank", "image_id"], kind="stable")
    if per_category is not None:
        frame = frame.groupby("category", dropna=False, sort=False).head(per_category)
    frame = frame.drop(columns="rank").reset_index(drop=True)
    return pa.Table.from_pandas(frame, schema=candidates.schema, preserve_index=False)


def select_images(candidates: pa.Table, select: SelectConfig, seed: int, limit: int | None) -> pa.Table:
    """The selection of a run: per-category sample, then at most ``limit`` images overall."""
    chosen = sample_per_category(candidates, select.per_category, seed)
    return chosen.slice(0, limit) if limit is not None else chosen


def category_counts(table: pa.Table) -> dict[str, int]:
    counts = pd.Series(table.column("category").to_pylist(), dtype=object).fillna("").value_counts()
    return {str(k): int(v) for k, v in sorted(counts.items())}
