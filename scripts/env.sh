# Source this file (bash) to use the built workspace: the venv, the colcon install, and the
# loopback-only DDS settings every process of the stack runs with (NOTES.md section 2).
_i2d_top="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -f "$_i2d_top/install/setup.bash" ]; then
  echo "workspace not built: run 'bash scripts/setup.sh' first" >&2
  return 1 2>/dev/null || exit 1
fi
export VIRTUAL_ENV="$_i2d_top/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# shellcheck disable=SC1091
COLCON_TRACE= source "$_i2d_top/install/setup.bash"
# The entry scripts (drive, topic) on PATH; the nodes stay under install/<pkg>/lib/<pkg>/.
export PATH="$_i2d_top/install/i2d_bringup/lib/i2d_bringup:$PATH"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE="$_i2d_top/src/i2d_common/i2d_common/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$FASTRTPS_DEFAULT_PROFILES_FILE"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/i2d-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
export PYGAME_HIDE_SUPPORT_PROMPT=1
unset _i2d_top
