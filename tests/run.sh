#!/usr/bin/env bash
# Sets up everything the test suite needs on a fresh machine, then runs the whole suite.
# CPU torch goes in first, so that the torch range in pyproject.toml does not pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  # open3d (the reference in several tests) needs libusb at import time
  if [ "$(id -u)" = 0 ]; then
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "tests/run.sh: libusb-1.0-0 is missing; open3d reference tests will fail to import" >&2
  fi
fi
python3 -m pip install -q torch==2.13.0
python3 -m pip install -q ".[test]"
# the reference implementations (open3d, spconv) must be there: a parity test that cannot import
# its reference fails here instead of skipping (tests/_references.py)
export SDT6D_REQUIRE_REFERENCES=1
# Warp's kernel cache lives in the repository, under the test run's control
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/.warp_cache}"
# run from tests/ so that the installed package, not the source tree, is imported
cd tests && exec python3 -m pytest -q -p no:cacheprovider "$@"
