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
# The default estimator (README, "Learning in robot time"): response-surface finds LQF within a few
# hundred ticks; 300 updates (9,000 ticks) show that it holds.
scenario="${1:-queues-lqf}"
if [ $# -gt 0 ]; then shift; fi
if [ $# -eq 0 ]; then set -- --estimator response-surface --iterations 300; fi
exec improper-mixer-run "$scenario" --out "$root/results/$scenario" "$@"
