#!/usr/bin/env bash
# Browser for the dashboard tests (tests/test_dashboard_browser.py): Debian's chromium.
#
# Playwright's Python package (a test dependency in pyproject.toml) drives it; its own
# browser download (`playwright install`) is never used: the tests launch
# /usr/bin/chromium through executable_path. Idempotent; needs root (or sudo) for apt.
set -euo pipefail

CHROMIUM=/usr/bin/chromium

if [ -x "$CHROMIUM" ]; then
    echo "setup-browser: $CHROMIUM present ($("$CHROMIUM" --version 2>/dev/null || echo unknown version))"
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO="sudo"
    else
        echo "setup-browser: $CHROMIUM is missing and this is not root; install it with: apt-get install -y chromium" >&2
        exit 1
    fi
fi

echo "setup-browser: installing chromium with apt-get"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends chromium fonts-dejavu-core
"$CHROMIUM" --version
