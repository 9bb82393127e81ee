#!/usr/bin/env bash
# Sets up .venv/ and install/ (scripts/setup.sh), then runs the whole test suite.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$root/log"
bash "$root/scripts/setup.sh"
# shellcheck disable=SC1091
. "$root/scripts/env.sh"
cd "$root"
exec python -m pytest -q -p no:cacheprovider "$@" test
