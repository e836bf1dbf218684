#!/usr/bin/env bash
# Run a command inside the workspace environment (venv + colcon install + loopback DDS).
set -e
# shellcheck disable=SC1091
source "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/env.sh"
exec "$@"
