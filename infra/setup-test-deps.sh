#!/usr/bin/env bash
# System packages the test suite needs beyond .venv, installed only when missing (`make test` runs it):
# - chromium: tests/test_report.py opens every run report in headless Chromium (Debian's package;
#   no browser is downloaded by a Python or npm tool).
set -euo pipefail

if [ ! -x /usr/bin/chromium ]; then
    if [ "$(id -u)" -ne 0 ]; then
        echo "setup-test-deps: /usr/bin/chromium is missing; run as root: apt-get install -y chromium" >&2
        exit 1
    fi
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium
fi
