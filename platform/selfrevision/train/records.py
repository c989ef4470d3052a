"""What a train run writes besides the weights: ``selfrevision.json`` in every checkpoint.

The metadata says how the checkpoint must be prompted (prompt format, system prompt, prompt id,
plan tags, base model, step); the evaluate job's ``checkpoint`` sources read it, so both sides
take the file name and the prompt formats from here.
"""

from __future__ import annotations

import json
from typing import Any, Literal, get_args

from selfrevision.io.filesystems import join_uri, resolve_filesystem

METADATA_FILE = "selfrevision.json"
# How a checkpoint is prompted: the bare request (the paper's SFT format) or a planning prompt.
PromptFormat = Literal["bare_request", "planning_instruction"]
PROMPT_FORMATS: tuple[str, ...] = get_args(PromptFormat)


def read_metadata(checkpoint: str) -> tuple[dict[str, Any], str]:
    """The metadata of a checkpoint (a local folder or an object-store URI), and a stamp that changes
    whenever the file is rewritten (its modification time): what tells a retrained checkpoint at the
    same path from the old one. Raises ``OSError`` (no such file) or ``ValueError`` (not JSON)."""
    fs, path = resolve_filesystem(join_uri(checkpoint, METADATA_FILE))
    with fs.open_input_stream(path) as handle:
        meta = json.loads(handle.read().decode())
    return meta, str(fs.get_file_info(path).mtime_ns)
