# Sourced by every project script: the ROS 2 environment of this checkout.
# Keeps DDS discovery on this machine (the default multicasts out of it).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# The wheels are ROS 2 Jazzy; tools that branch on the distribution (ros2 CLI, rosdep) read this.
export ROS_DISTRO=jazzy
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
IMPROPER_MIXER_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export IMPROPER_MIXER_ROOT
export HOME="${HOME:-$IMPROPER_MIXER_ROOT}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-$IMPROPER_MIXER_ROOT/log/ros}"
export MPLBACKEND=Agg
case $- in *u*) _im_nounset=1; set +u ;; *) _im_nounset=0 ;; esac
# shellcheck disable=SC1091
. "$IMPROPER_MIXER_ROOT/.venv/bin/activate"
[ "$_im_nounset" = 1 ] && set -u
unset _im_nounset
# The wheels install a full ament prefix into the venv; install/setup.bash does not add it.
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
if [ -f "$IMPROPER_MIXER_ROOT/install/setup.bash" ]; then
  # colcon's setup scripts read unset variables: relax `set -u` while sourcing them.
  case $- in *u*) _im_nounset=1; set +u ;; *) _im_nounset=0 ;; esac
  # shellcheck disable=SC1091
  . "$IMPROPER_MIXER_ROOT/install/setup.bash"
  [ "$_im_nounset" = 1 ] && set -u
  unset _im_nounset
fi
