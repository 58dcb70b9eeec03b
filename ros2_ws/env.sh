# Source this file for a shell with the workspace: `source ros2_ws/env.sh`.
# It activates ros2_ws/.venv, the real ROS 2 Jazzy if /opt/ros/jazzy exists, the built
# workspace (ros2_ws/install), and puts `pbf` (and, without a real ROS 2, the workspace's
# `ros2` subset) on PATH.  `--no-workspace` skips the built workspace (used while building).
_pbf_ws=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)
_pbf_ros_setup=${PBF_ROS_SETUP:-/opt/ros/jazzy/setup.bash}
if [ ! -x "$_pbf_ws/.venv/bin/python" ]; then
  echo "env.sh: $_pbf_ws/.venv is missing; run 'make setup' first" >&2
  return 1 2>/dev/null || exit 1
fi
if [ -f "$_pbf_ros_setup" ]; then
  # shellcheck disable=SC1090
  . "$_pbf_ros_setup"
fi
# shellcheck disable=SC1091
VIRTUAL_ENV_DISABLE_PROMPT=1 . "$_pbf_ws/.venv/bin/activate"
if [ ! -f "$_pbf_ros_setup" ]; then
  # The wheels install ament packages into the venv prefix.
  case ":${AMENT_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
  esac
fi
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
# One BLAS thread: on this 2-core machine, with the nodes sharing it, OpenBLAS's threads
# made a 320 x 320 Cholesky take 0.4 s instead of 1 ms (docs/design-notes.md).
export OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
if [ "${1:-}" != "--no-workspace" ]; then
  if [ -f "$_pbf_ws/install/local_setup.bash" ] && [ -n "${BASH_VERSION:-}" ]; then
    # shellcheck disable=SC1091
    . "$_pbf_ws/install/local_setup.bash"
  elif [ -f "$_pbf_ws/install/local_setup.sh" ]; then
    # shellcheck disable=SC1091
    COLCON_CURRENT_PREFIX="$_pbf_ws/install" . "$_pbf_ws/install/local_setup.sh"
  fi
  case ":$PATH:" in
    *":$_pbf_ws/bin:"*) ;;
    *) export PATH="$_pbf_ws/bin:$PATH" ;;
  esac
  if [ ! -f "$_pbf_ros_setup" ]; then
    case ":$PATH:" in
      *":$_pbf_ws/bin-ros2:"*) ;;
      *) export PATH="$_pbf_ws/bin-ros2:$PATH" ;;
    esac
  fi
fi
unset _pbf_ws _pbf_ros_setup
