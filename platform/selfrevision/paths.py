"""Where the project's own files live: the repository, its ``conf/`` and the local build cache.

A leaf module (standard library only), so the low layers that need a cache path (the tiny-model
builder, the demo set) do not import the job contract to get one.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def conf_dir() -> Path:
    """``conf/`` of the working directory (as ``ray job submit --working-dir`` lays it out), else the repo's."""
    override = os.environ.get("SELFREVISION_CONF_DIR")
    if override:
        return Path(override)
    local = Path.cwd() / "conf"
    return local if local.is_dir() else REPO_ROOT / "conf"


def cache_root() -> Path:
    """Where built tiny models and the demo set are kept: ``SELFREVISION_CACHE``, else ``~/.cache/selfrevision``."""
    return Path(os.environ.get("SELFREVISION_CACHE") or Path.home() / ".cache" / "selfrevision")
