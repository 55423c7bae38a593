#!/usr/bin/env bash
# Idempotent setup of CASE on ROS 2 (run by `make setup`, which `make test` and `make demo`
# depend on). Creates only what is missing or out of date:
#   1. the venv .venv (Python 3.11),
#   2. the pinned requirements in it (requirements.txt, constrained by requirements-lock.txt),
#   3. the fix of the ROS 2 wheels' rosidl CMake exports (scripts/setup/fix_rosidl_cmake.py),
#   4. a .pth file putting craft_sim/ and case_agent/ (the pure-Python cores) on sys.path,
#   5. a colcon build of ros_ws (case_msgs, craft_sim, case_agent) with --symlink-install,
#   6. the `ros2` stand-in (scripts/ros2) as .venv/bin/ros2, unless a real ros2 is on PATH.
# Stamp files make a second run with nothing to do take well under a second.
# See docs/setup.md.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON311="${PYTHON311:-/root/.pyenv/versions/3.11.7/bin/python3.11}"
VENV="$ROOT/.venv"
VPY="$VENV/bin/python"
WS="$ROOT/ros_ws"
PKGS=(case_msgs craft_sim case_agent)
# Bump to force a reinstall / rebuild everywhere when this script's logic changes.
SETUP_VERSION=1

log() { echo "[setup] $*"; }

# Serialise concurrent runs (two `make test` at once would otherwise pip/colcon together).
if command -v flock >/dev/null 2>&1; then
    exec 9>"/tmp/case_setup_$(printf '%s' "$ROOT" | sha256sum | cut -c1-16).lock"
    flock 9
fi

# Drop pip's warnings about index folders of this machine's pip config that do not exist.
quiet_pip() {
    "$VPY" -m pip "$@" 2>&1 | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
}

# --- 1. venv -------------------------------------------------------------------------------
venv_ok() {
    [ -x "$VPY" ] &&
        [ "$(cat "$VENV/.stamp-venv" 2>/dev/null)" = "$ROOT" ] &&
        "$VPY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null
}
if ! venv_ok; then
    log "creating venv $VENV with $PYTHON311"
    rm -rf "$VENV"
    "$PYTHON311" -m venv "$VENV"
    printf '%s' "$ROOT" > "$VENV/.stamp-venv"
fi
SITE="$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"

# --- 2. requirements -----------------------------------------------------------------------
REQ_HASH="$(cat requirements.txt requirements-lock.txt <(echo "$SETUP_VERSION") \
    | sha256sum | cut -c1-64)"
if [ "$(cat "$VENV/.stamp-requirements" 2>/dev/null)" != "$REQ_HASH" ]; then
    log "installing pinned requirements into $VENV"
    rm -f "$VENV/.stamp-requirements"
    PIP_PIN="$(grep -E '^pip==' requirements-lock.txt || true)"
    if [ -n "$PIP_PIN" ]; then
        quiet_pip install --disable-pip-version-check -q "$PIP_PIN"
    fi
    quiet_pip install --disable-pip-version-check -q \
        -r requirements.txt -c requirements-lock.txt
    # The wheels were reinstalled: their CMake exports need the fix again (step 3).
    "$VPY" scripts/setup/fix_rosidl_cmake.py
    printf '%s' "$REQ_HASH" > "$VENV/.stamp-requirements"
fi

# --- 3. rosidl CMake export fix (idempotent; only runs while a wheel path is left) ---------
if grep -lqs '/opt/python/' "$VENV"/share/*/cmake/*__rosidl_generator_pyExport.cmake; then
    "$VPY" scripts/setup/fix_rosidl_cmake.py
fi

# --- 4. .pth for the pure-Python cores -----------------------------------------------------
PTH="$SITE/case_repo.pth"
PTH_WANT="$(printf '%s\n%s' "$ROOT/craft_sim" "$ROOT/case_agent")"
if [ "$(cat "$PTH" 2>/dev/null)" != "$PTH_WANT" ]; then
    log "writing $PTH"
    printf '%s\n' "$PTH_WANT" > "$PTH"
fi

# --- 5. colcon build of ros_ws -------------------------------------------------------------
STAMPS="$WS/build/.case_setup"
BUILD_KEY="$(printf '%s\n%s\n%s' "$REQ_HASH" "$ROOT" "symlink-install" | sha256sum | cut -c1-64)"
if [ "$(cat "$STAMPS/key" 2>/dev/null)" != "$BUILD_KEY" ]; then
    # Built against another venv or checkout, or never built: start clean.
    rm -rf "$WS/build" "$WS/install" "$WS/log"
fi
mkdir -p "$STAMPS"
printf '%s' "$BUILD_KEY" > "$STAMPS/key"

# A package needs building when it was never built, or when a file of its source (not a
# cache) is newer than its stamp. With --symlink-install, edits to Python files are live
# anyway; rebuilding such a package costs about 1 s.
stale=()
for pkg in "${PKGS[@]}"; do
    stamp="$STAMPS/$pkg.stamp"
    if [ ! -f "$stamp" ] || [ ! -e "$WS/install/$pkg/share/colcon-core/packages/$pkg" ]; then
        stale+=("$pkg")
    elif [ -n "$(find "$ROOT/$pkg" \( -name __pycache__ -o -name '*.egg-info' \
            -o -name .pytest_cache \) -prune -o -type f -newer "$stamp" -print -quit)" ]; then
        stale+=("$pkg")
    fi
done
if [ "${#stale[@]}" -gt 0 ]; then
    log "colcon build (--symlink-install) of: ${stale[*]}"
    for pkg in "${stale[@]}"; do touch "$STAMPS/$pkg.stamp.new"; done
    (cd "$WS" && AMENT_PREFIX_PATH="$VENV" "$VENV/bin/colcon" build --symlink-install \
        --event-handlers status- --packages-select "${stale[@]}")
    for pkg in "${stale[@]}"; do mv "$STAMPS/$pkg.stamp.new" "$STAMPS/$pkg.stamp"; done
fi

# --- 6. ros2 stand-in ----------------------------------------------------------------------
# ros2cli is not on PyPI. scripts/ros2 implements `ros2 run` and `ros2 bag info`; it is
# installed as .venv/bin/ros2 only when no ros2 is found on the PATH outside the venv (a
# real ROS 2 install wins), and removed again once one is. Another checkout's stand-in (its
# venv active in this shell) is not a real ros2, as scripts/ros2 itself judges at run time.
# See docs/ros.md.
STANDIN="$VENV/bin/ros2"
STANDIN_WANT="$(printf '#!/bin/sh\n# ros2-standin: written by scripts/setup_env.sh; see docs/ros.md\nexec "%s" "%s" "$@"' \
    "$VPY" "$ROOT/scripts/ros2")"
SYS_PATH="$(printf '%s' "${PATH:-}" | tr ':' '\n' | grep -vxF "$VENV/bin" | paste -sd: - || true)"
REAL_ROS2=""
IFS=: read -ra SYS_DIRS <<< "$SYS_PATH"
for dir in "${SYS_DIRS[@]}"; do
    cand="${dir:-.}/ros2"
    if [ -f "$cand" ] && [ -x "$cand" ] && ! grep -q 'ros2-standin' "$cand" 2>/dev/null; then
        REAL_ROS2="$cand"
        break
    fi
done
if [ -n "$REAL_ROS2" ]; then
    if [ -f "$STANDIN" ] && grep -q 'ros2-standin' "$STANDIN"; then
        log "a real ros2 is on PATH ($REAL_ROS2): removing the stand-in $STANDIN"
        rm -f "$STANDIN"
    fi
elif [ "$(cat "$STANDIN" 2>/dev/null)" != "$STANDIN_WANT" ]; then
    log "installing the ros2 stand-in as $STANDIN"
    printf '%s\n' "$STANDIN_WANT" > "$STANDIN.tmp"
    chmod +x "$STANDIN.tmp"
    mv "$STANDIN.tmp" "$STANDIN"
fi

log "ready (source scripts/ros_env.sh for the ROS 2 environment)"
