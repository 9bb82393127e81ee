#!/usr/bin/env bash
# Sets up .venv/ and install/, then runs the main job: a learning run through the real ROS 2 graph
# (simulator, base controllers and mixer as separate processes), recorded to a bag under bags/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$root/log"
bash "$root/scripts/setup.sh"
# shellcheck disable=SC1091
. "$root/scripts/env.sh"
cd "$root"
exec improper-mixer-run "${1:-queues-lqf}" --out "$root/results/${1:-queues-lqf}" "${@:2}"
