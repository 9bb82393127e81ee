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
# Fast graph settings (README, Results): the score estimator learns LQF within ~50k ticks.
scenario="${1:-queues-lqf}"
if [ $# -gt 0 ]; then shift; fi
if [ $# -eq 0 ]; then set -- --estimator score --learning-rate 0.03 --episodes 10 --iterations 170; fi
exec improper-mixer-run "$scenario" --out "$root/results/$scenario" "$@"
