#!/usr/bin/env bash
# Sets up .venv/ and install/ (scripts/setup.sh), then runs the whole test suite.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$root/log"
bash "$root/scripts/setup.sh"
# shellcheck disable=SC1091
. "$root/scripts/env.sh"
cd "$root"
# Two workers, a test file each at a time (module fixtures stay in one worker; conftest gives each
# worker its own ROS domains). IMPROPER_MIXER_TEST_WORKERS=0 runs in this process, one test at a time.
exec python -m pytest -q -p no:cacheprovider -n "${IMPROPER_MIXER_TEST_WORKERS:-2}" --dist loadfile "$@" test
