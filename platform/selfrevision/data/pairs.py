"""The pair record every job reads and writes: its columns and its ids.

A pair is an image and a user request. Whatever ``input=`` a pair came from
(:mod:`selfrevision.data.inputs`), it carries the columns of :data:`PAIR_COLUMNS`, so later
stages never care where it came from.
"""

from __future__ import annotations

import hashlib

PAIR_COLUMNS = ["pair_id", "image_path", "request", "source", "category", "items", "reference_plan",
                "robot_response"]


def example_id(image_digest: str, request: str) -> str:
    """The stable id of an example: a hash of its image's content digest and its request."""
    return hashlib.sha256(f"{image_digest}\x00{request}".encode()).hexdigest()[:32]


def pair_id(image_path: str, request: str) -> str:
    return hashlib.sha1(f"{image_path}\x00{request}".encode()).hexdigest()[:16]
