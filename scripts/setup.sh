#!/usr/bin/env bash
# One-command set-up of the workspace on a fresh Debian 12 machine (or a second, fast run):
#   1. system packages the build needs (cmake, ninja, g++), installed with apt when missing;
#   2. the virtual environment .venv with every Python package pinned by constraints.txt;
#   3. the repair the ROS wheels need (their CMake files point into the wheel build container);
#   4. colcon build of the workspace into install/.
# A second run re-checks each step and changes nothing that is already in place.
set -euo pipefail
top="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$top"
log() { printf '[setup] %s\n' "$*"; }

# 1. System packages ---------------------------------------------------------------------------
missing=()
command -v cmake >/dev/null || missing+=(cmake)
command -v ninja >/dev/null || missing+=(ninja-build)
command -v g++ >/dev/null || missing+=(g++)
command -v make >/dev/null || missing+=(make)
if [ ${#missing[@]} -gt 0 ]; then
  log "installing system packages: ${missing[*]}"
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq "${missing[@]}";
  else sudo apt-get update -qq && sudo apt-get install -y -qq "${missing[@]}"; fi
fi

# 2. Virtual environment -----------------------------------------------------------------------
PY="${I2D_PYTHON:-}"
if [ -z "$PY" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      PY="$cand"; break
    fi
  done
fi
[ -n "$PY" ] || { echo "[setup] Python 3.11 is required (the ROS 2 Jazzy wheels are cp311)" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $PY"
  "$PY" -m venv .venv
fi
stamp_want="$(cat requirements.txt constraints.txt | sha256sum | cut -d' ' -f1)"
stamp_have="$(cat .venv/.setup-stamp 2>/dev/null || true)"
if [ "$stamp_want" != "$stamp_have" ]; then
  log "installing pinned Python packages (about a minute on a fresh machine)"
  # (this machine's pip configuration names local index folders that may be absent: drop those lines)
  .venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt -c constraints.txt 2>&1 \
    | { grep -v 'is ignored: it is neither a file nor a directory' || true; }
  echo "$stamp_want" > .venv/.setup-stamp
else
  log "Python packages already installed"
fi

# 3. Repair the wheels' CMake files -------------------------------------------------------------
# About 20 exported CMake files hard-code /opt/python/cp311-cp311/... (NOTES.md section 1).
.venv/bin/python scripts/repair_ros_wheels.py

# 4. Build the workspace -------------------------------------------------------------------------
log "colcon build"
mkdir -p log
if ! (
  export VIRTUAL_ENV="$top/.venv"
  export PATH="$VIRTUAL_ENV/bin:$PATH"
  export AMENT_PREFIX_PATH="$VIRTUAL_ENV"
  colcon --log-base log build --symlink-install --event-handlers console_cohesion- summary+
) > log/colcon-last.txt 2>&1; then
  cat log/colcon-last.txt
  echo "[setup] colcon build failed (full output above, logs in log/)" >&2
  exit 1
fi
tail -n 3 log/colcon-last.txt
log "done: 'source scripts/env.sh' puts the workspace on your shell"
