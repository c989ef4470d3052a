"""What a train run writes besides the weights: ``selfrevision.json`` in every checkpoint.

The metadata says how the checkpoint must be prompted (prompt format, system prompt, prompt id,
plan tags, base model, step); the evaluate job's ``checkpoint`` sources read it, so both sides
take the file name and the prompt formats from here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal, get_args

METADATA_FILE = "selfrevision.json"
# How a checkpoint is prompted: the bare request (the paper's SFT format) or a planning prompt.
PromptFormat = Literal["bare_request", "planning_instruction"]
PROMPT_FORMATS: tuple[str, ...] = get_args(PromptFormat)


def read_metadata(folder: str | Path) -> dict[str, Any]:
    """The metadata of a local checkpoint folder."""
    return json.loads((Path(folder) / METADATA_FILE).read_text())
