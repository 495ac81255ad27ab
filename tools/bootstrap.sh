#!/usr/bin/env bash
# Set up faultplane for development on a fresh Debian/Ubuntu machine: a virtualenv in
# .venv with faultplane (editable), the ROS 2 Jazzy wheels from PyPI (the `wheels` extra:
# no sourced ROS needed) and the test tools. Idempotent. Python 3.11 by default (what CI
# runs); PYTHON=python3.12 ./tools/bootstrap.sh for another one. With a sourced
# /opt/ros/jazzy instead of the wheels, see docs/integration.md.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
if ! "$PYTHON" -c 'import sys; assert sys.version_info >= (3, 11)' >/dev/null 2>&1; then
    echo "bootstrap: $PYTHON not found or older than 3.11: faultplane needs CPython 3.11 or" \
         "newer (set PYTHON=python3.12 to use another one)" >&2
    exit 1
fi

if [ ! -x .venv/bin/python ]; then
    if ! "$PYTHON" -m venv .venv 2>/dev/null; then
        # Debian and Ubuntu ship venv separately (python3.11-venv, python3.12-venv, ...).
        rm -rf .venv
        SUDO=""
        if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
        $SUDO apt-get update -qq
        $SUDO apt-get install -y -qq "$(basename "$PYTHON")-venv"
        "$PYTHON" -m venv .venv
    fi
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[wheels,test,report]"

# The reports' browser test (tests/system/test_report_run.py) renders pages in a real
# headless Chromium: Debian's `chromium` package, installed here when apt-get can (as
# root, or with sudo that needs no password); without it that test skips, saying so.
# FAULTPLANE_NO_CHROMIUM=1 leaves it out.
if [ -z "${FAULTPLANE_NO_CHROMIUM:-}" ] && ! command -v chromium >/dev/null 2>&1; then
    SUDO=""
    if [ "$(id -u)" != 0 ]; then SUDO="sudo -n"; fi
    if command -v apt-get >/dev/null 2>&1 && { [ -z "$SUDO" ] || sudo -n true 2>/dev/null; }; then
        $SUDO apt-get update -qq && $SUDO apt-get install -y -qq chromium >/dev/null \
            || echo "bootstrap: could not install chromium: the browser test will skip" >&2
    else
        echo "bootstrap: no chromium (and no apt-get as root): the browser test will skip" >&2
    fi
fi
