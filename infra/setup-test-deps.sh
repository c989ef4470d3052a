#!/usr/bin/env bash
# System packages the test suite needs beyond .venv, installed only when missing (`make test` runs it):
# - chromium: tests/test_report.py opens every run report in headless Chromium, found on PATH as
#   `chromium` (Debian's package; no browser is downloaded by a Python or npm tool).
set -euo pipefail

if ! command -v chromium >/dev/null; then
    if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
        echo "setup-test-deps: no chromium on PATH; install it (Debian, as root: apt-get install -y chromium)" >&2
        exit 1
    fi
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium
fi
