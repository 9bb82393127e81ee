# Sourced by every project script: the ROS 2 environment of this checkout.
# Keeps DDS discovery on this machine (the default multicasts out of it).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
IMPROPER_MIXER_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export IMPROPER_MIXER_ROOT
export HOME="${HOME:-$IMPROPER_MIXER_ROOT}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-$IMPROPER_MIXER_ROOT/log/ros}"
export MPLBACKEND=Agg
# shellcheck disable=SC1091
. "$IMPROPER_MIXER_ROOT/.venv/bin/activate"
# The wheels install a full ament prefix into the venv; install/setup.bash does not add it.
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
if [ -f "$IMPROPER_MIXER_ROOT/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$IMPROPER_MIXER_ROOT/install/setup.bash"
fi
