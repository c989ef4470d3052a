"""Named pause points, so crash tests can SIGKILL a job at a moment too short to hit by watching files.

Exactly-once is a claim about what a kill at *any* moment leaves behind. Most moments a test
reaches by watching the outputs (N shards written, the first actor up); the final de-duplication
takes milliseconds, so it has a pause point. With ``SELFREVISION_PAUSE_AT`` unset, as always
outside those tests, :func:`pause_point` does nothing; set to a point's name, the process that
reaches it prints ``selfrevision: paused at <name>`` to stderr and sleeps until it is killed.

Points: ``dedup`` (:func:`selfrevision.io.deduplicate_shards`, after its first shard rewrite,
with the others not yet done).
"""

from __future__ import annotations

import os
import sys
import time

PAUSE_ENV = "SELFREVISION_PAUSE_AT"


def pause_point(name: str) -> None:
    if os.environ.get(PAUSE_ENV) != name:
        return
    print(f"selfrevision: paused at {name}", file=sys.stderr, flush=True)
    while True:
        time.sleep(3600)
