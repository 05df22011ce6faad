#!/usr/bin/env bash
# Runs the whole test suite in the venv. pytest's exit code 5 ("no tests collected")
# is turned into a failure with a clear message: a suite that runs nothing is broken.
set -uo pipefail
cd "$(dirname "$0")/.."
export ANNY_CACHE_DIR=$PWD/.cache/anny
started=$SECONDS
.venv/bin/python -m pytest "$@"
rc=$?
elapsed=$((SECONDS - started))
echo "tests took $((elapsed / 60)) min $((elapsed % 60)) s (exit $rc)"
if [ "$rc" = 5 ]; then
  echo "pytest collected no tests: treating as failure" >&2
  exit 1
fi
exit "$rc"
