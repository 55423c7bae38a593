# shellcheck shell=bash
# Source this file (bash) for the ROS 2 environment of CASE on ROS 2:
#     source scripts/ros_env.sh
# It activates .venv, adds the venv (the ROS 2 wheels' prefix) to AMENT_PREFIX_PATH, sources
# ros_ws/install/setup.bash (case_msgs, craft_sim, case_agent) and sets the middleware and
# discovery settings. Run `make setup` first. `make test` and `make demo` source it.
_case_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ ! -f "$_case_root/.venv/bin/activate" ] || [ ! -f "$_case_root/ros_ws/install/setup.bash" ]
then
    echo "ros_env.sh: run 'make setup' first" >&2
    unset _case_root
    return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
source "$_case_root/.venv/bin/activate"
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$_case_root/.venv:"*) ;;
    *) export AMENT_PREFIX_PATH="$_case_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
# colcon's setup scripts read unset variables: source them without `set -u`.
_case_nounset="$(set +o | grep nounset)"
set +u
# shellcheck disable=SC1091
source "$_case_root/ros_ws/install/setup.bash"
eval "$_case_nounset"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
# The distribution of the ROS 2 wheels (a sourced ROS 2 install sets its own).
export ROS_DISTRO="${ROS_DISTRO:-kilted}"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTDDS_DEFAULT_PROFILES_FILE="$_case_root/config/fastdds_localhost.xml"
unset _case_root _case_nounset
