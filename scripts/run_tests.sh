#!/usr/bin/env bash
# Run every test of the workspace (called by `make test` after setup + build, inside env.sh).
# Tests import the Python packages from the source tree (edits are tested without a
# rebuild); evspec_msgs and the ros2-run contract tests use the built install/ space.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export PYTHONPATH="$ROOT/evspec_driver:$ROOT/evspec_depth:$ROOT/evspec_spectral:$ROOT/evspec_segmentation${PYTHONPATH:+:$PYTHONPATH}"
t0=$(date +%s)
python -m pytest "$@"
rc=$?
t1=$(date +%s)
[[ -f .setup-timing ]] && cat .setup-timing
echo "tests_s=$((t1 - t0))"
# pytest exit 5 = no tests collected: that is a failure of the suite, not a pass.
exit $rc
