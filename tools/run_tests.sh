#!/usr/bin/env bash
# The whole test suite, as `make test` and CI run it (after `make setup`, inside tools/env.sh):
# lint and format check, the Python tests (ROS-free units and real-rclpy system tests),
# and the firmware's host tests and Cortex-M3 cross-build. Exits non-zero when anything
# fails or when no test ran.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== ruff (lint + format check)"
ruff check src test tools bench
ruff format --check src test tools bench

if [ -f firmware/Makefile ]; then
  echo "== firmware (host tests against the shared vectors, Cortex-M3 cross-build)"
  make -C firmware test cross
fi

echo "== pytest (last, so that its summary is the closing line)"
status=0
python -m pytest -p no:cacheprovider --timeout=600 --durations=30 "$@" || status=$?
if [ "$status" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
[ "$status" -eq 0 ] || exit "$status"

