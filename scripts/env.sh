# Source me: `source scripts/env.sh`. Activates the venv and the colcon workspace.
# shellcheck shell=bash
LFL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export LFL_ROOT
# Default DDS discovery multicasts out of the network interface; keep all discovery on this host.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Other hosts only as named unicast peers (opt-in): LFL_PEERS="host1;host2".
if [ -n "${LFL_PEERS:-}" ]; then export ROS_STATIC_PEERS="$LFL_PEERS"; fi
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# A killed reader is dropped after a 5 s participant lease, not 20 s (a profile of your own wins).
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}${FASTDDS_DEFAULT_PROFILES_FILE:-}" ]; then
  export FASTRTPS_DEFAULT_PROFILES_FILE="$LFL_ROOT/lfl_nodes/lfl_nodes/nodes/fastdds_profile.xml"
fi
# shellcheck disable=SC1091
source "$LFL_ROOT/.venv/bin/activate"
export AMENT_PREFIX_PATH="$LFL_ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# colcon's setup scripts reference unset variables; relax nounset while sourcing them.
case $- in *u*) _lfl_u=1; set +u ;; *) _lfl_u=0 ;; esac
# shellcheck disable=SC1091
source "$LFL_ROOT/ros_ws/install/setup.bash"
[ "$_lfl_u" = 1 ] && set -u
unset _lfl_u
