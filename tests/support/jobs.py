"""Run a job as a user does, ``python jobs/<job>.py key=value ...`` in a child process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def run_job_process(job: str, *args: str, env: dict[str, str] | None = None,
                    timeout: float = 300) -> subprocess.CompletedProcess:
    """The finished process (exit code, stdout, stderr); ``env`` is added to this process's environment."""
    return subprocess.run([sys.executable, f"jobs/{job}.py", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})
