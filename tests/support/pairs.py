"""Write a small distill input: ``requests.csv`` (columns ``image``, ``request``) beside its images."""

from __future__ import annotations

import csv
from pathlib import Path

from PIL import Image


def write_pairs(folder: Path, n: int) -> Path:
    """``n`` pairs in ``folder``, each its own 64x48 image and request, so every example id differs."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "requests.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image", "request"])
        for i in range(n):
            Image.new("RGB", (64, 48), (i * 15 % 256, 100, (200 - i * 10) % 256)).save(folder / f"scene{i}.png")
            writer.writerow([f"scene{i}.png", f"Put the cup number {i} in the sink."])
    return folder
