"""The built-in demo set: tabletop block scenes and simple household scenes drawn by the project.

``make demo`` and the tests need image + request pairs without downloading anything. The block
scenes mirror the paper's block-building evaluation (uniquely coloured blocks on a table, the 14
goals of its appendix); the household scenes give the planner something kitchen-like to talk
about. Everything is drawn deterministically with PIL from a seed, written once to the cache and
reused.
"""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, ImageDraw

from selfrevision.paths import cache_root

DEMO_VERSION = "demo-v1"

# The 14 block-building goals listed in the paper's appendix.
BLOCK_GOALS = [
    "Form a shape of an uppercase X with the blocks.",
    "Form a shape of an uppercase O with the blocks.",
    "Form a shape of an uppercase Y with the blocks.",
    "Form a shape of an uppercase V with the blocks.",
    "Form a shape of an uppercase W with the blocks.",
    "Form a diagonal line.",
    "Form two diagonal lines.",
    "Form two vertical lines.",
    "Form two horizontal lines.",
    "Create a smiley face.",
    "Create a frowning face.",
    "Form a shape of triangle with the blocks.",
    "Form the shape of a house.",
    "Form a rainbow.",
]

BLOCK_COLOURS = {
    "red": (220, 40, 40),
    "orange": (245, 140, 30),
    "yellow": (240, 220, 40),
    "green": (50, 170, 70),
    "blue": (40, 90, 220),
    "purple": (140, 60, 190),
    "pink": (240, 130, 180),
    "brown": (130, 80, 40),
}

HOUSEHOLD_REQUESTS = {
    "kitchen": [
        "Can you put the red cup next to the sink?",
        "Please clear the plates off the counter.",
        "I'm thirsty, can you bring me the green bottle?",
    ],
    "office": [
        "Can you tidy up the papers on the desk?",
        "Please put the blue book back on the shelf.",
        "Could you move the mug away from the laptop?",
    ],
}


def draw_block_scene(n_blocks: int, seed: int, size: int = 336) -> tuple[Image.Image, list[str]]:
    """A top-down table with ``n_blocks`` uniquely coloured blocks; returns the image and colours."""
    rng = random.Random(seed)
    image = Image.new("RGB", (size, size), (200, 170, 120))
    draw = ImageDraw.Draw(image)
    margin = size // 12
    draw.rectangle([margin, margin, size - margin, size - margin], fill=(222, 196, 150), outline=(120, 90, 50))
    colours = rng.sample(list(BLOCK_COLOURS), n_blocks)
    block = size // 11
    placed: list[tuple[int, int]] = []
    for colour in colours:
        for _ in range(200):
            x = rng.randint(margin + 4, size - margin - block - 4)
            y = rng.randint(margin + 4, size - margin - block - 4)
            if all(abs(x - px) > block + 4 or abs(y - py) > block + 4 for px, py in placed):
                break
        placed.append((x, y))
        draw.rectangle([x + 3, y + 3, x + block + 3, y + block + 3], fill=(150, 120, 80))  # shadow
        draw.rectangle([x, y, x + block, y + block], fill=BLOCK_COLOURS[colour], outline=(40, 40, 40))
    return image, colours


def draw_household_scene(kind: str, seed: int, size: int = 336) -> Image.Image:
    """A simple frontal room: a counter or desk with a few coloured objects on it."""
    rng = random.Random(seed)
    wall = (225, 225, 210) if kind == "kitchen" else (205, 215, 230)
    image = Image.new("RGB", (size, size), wall)
    draw = ImageDraw.Draw(image)
    top = int(size * 0.6)
    draw.rectangle([0, top, size, size], fill=(150, 110, 70) if kind == "office" else (180, 180, 185))
    if kind == "kitchen":
        draw.rectangle([int(size * 0.55), top - 8, int(size * 0.85), top + 10], fill=(120, 130, 140))  # sink
        draw.rectangle([int(size * 0.05), int(size * 0.1), int(size * 0.3), top], fill=(240, 240, 245))
    else:
        draw.rectangle([int(size * 0.6), int(size * 0.1), int(size * 0.95), int(size * 0.45)], fill=(120, 80, 50))
        draw.rectangle([int(size * 0.3), top - 40, int(size * 0.55), top], fill=(40, 40, 45))  # laptop
    for colour in rng.sample(["red", "green", "blue", "yellow", "orange"], 3):
        x = rng.randint(10, size - 50)
        draw.ellipse([x, top - 30, x + 28, top], fill=BLOCK_COLOURS[colour], outline=(30, 30, 30))
    return image


def _build(out: Path) -> None:
    images = out / "images"
    images.mkdir(parents=True)
    rows = []

    def add(name: str, image: Image.Image, requests: list[str], source: str, category: str, items: str):
        path = images / f"{name}.png"
        image.save(path)
        for i, request in enumerate(requests):
            pair_id = hashlib.sha1(f"{name}|{i}|{request}".encode()).hexdigest()[:16]
            rows.append(
                {"pair_id": pair_id, "image_path": str(path), "request": request, "source": source,
                 "category": category, "items": items, "reference_plan": None, "robot_response": None}
            )

    for index, n_blocks in enumerate((6, 8)):
        image, colours = draw_block_scene(n_blocks, seed=100 + index)
        items = ", ".join(f"{c} block" for c in colours)
        add(f"blocks_{n_blocks}_{index}", image, BLOCK_GOALS, "demo-blocks", f"blocks-{n_blocks}", items)
    for index, (kind, requests) in enumerate(HOUSEHOLD_REQUESTS.items()):
        add(f"{kind}_{index}", draw_household_scene(kind, seed=200 + index), requests, "demo-household", kind, "")
    pq.write_table(pa.Table.from_pylist(rows), out / "pairs.parquet")


def demo_dataset_dir() -> Path:
    """The demo set's folder (``pairs.parquet`` + ``images/``), built on first use, atomically."""
    target = cache_root() / DEMO_VERSION
    if (target / "pairs.parquet").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{DEMO_VERSION}."))
    try:
        _build(tmp)
        # The parquet holds absolute paths, so rewrite them for the final location before the rename.
        table = pq.read_table(tmp / "pairs.parquet")
        paths = [p.replace(str(tmp), str(target)) for p in table.column("image_path").to_pylist()]
        table = table.set_column(table.schema.get_field_index("image_path"), "image_path", pa.array(paths))
        pq.write_table(table, tmp / "pairs.parquet")
        os.rename(tmp, target)
    except OSError:
        if not (target / "pairs.parquet").is_file():  # lost a race only if the winner finished
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target
