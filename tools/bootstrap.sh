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

SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
APT_UPDATED=""
apt_install() {
    if [ -z "$APT_UPDATED" ]; then $SUDO apt-get update -qq; APT_UPDATED=1; fi
    $SUDO apt-get install -y -qq "$@"
}

if [ ! -x .venv/bin/python ]; then
    if ! "$PYTHON" -m venv .venv 2>/dev/null; then
        # Debian and Ubuntu ship venv separately (python3.11-venv, python3.12-venv, ...).
        rm -rf .venv
        apt_install "$(basename "$PYTHON")-venv"
        "$PYTHON" -m venv .venv
    fi
fi
# rmw_faultplane (native/) and the native tests' C nodes need a C compiler.
if ! command -v cc >/dev/null 2>&1 || ! command -v nm >/dev/null 2>&1; then
    apt_install gcc libc6-dev binutils
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[wheels,test,report]"
# The first install builds faultplane before the ROS wheels are in, so without the rmw
# headers the shim is skipped (setup.py); build it now that they are there.
if [ ! -f agent/native/librmw_faultplane.so ]; then
    .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
fi
# Every node process imports the agent at start: its bytecode is compiled once here, so
# that no process compiles it again (with PYTHONDONTWRITEBYTECODE set, each would).
.venv/bin/python -m compileall -q agent coordinator >/dev/null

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
