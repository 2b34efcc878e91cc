#!/usr/bin/env bash
# Installs everything hltst-twin needs on a fresh machine, from this repository's own files.
# - Debian's libtbb12 for ecospy (the independent FMI master used by the tests), when apt-get is usable;
# - gcc when there is no C compiler (for the FMUs' native loader), likewise;
# - Debian's gcc-mingw-w64-x86-64 (the FMUs' win64 loader), likewise;
# - Debian's xvfb, mesa-vulkan-drivers and libvulkan1 so the Rerun viewer renders headless (the replay
#   screenshot test and scripts/replay_screenshot.py), when apt-get is usable;
# - the package itself (editable) with its test extra, every dependency at the exact version of
#   requirements/lock.txt (a pip constraints file; refresh it with scripts/lock.sh), so CI, a newcomer in a
#   fresh venv and a developer get the same set.
set -euo pipefail
cd "$(dirname "$0")/.."
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ] && ! ldconfig -p 2>/dev/null | grep -q libtbb.so.12; then
  apt-get update -qq >/dev/null 2>&1 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libtbb12 >/dev/null 2>&1 || echo "install.sh: could not install libtbb12 (ecospy tests will fail)" >&2
fi
# a C compiler for the FMUs' native loader (twin/fmu/native/fmu_loader.c); without one, twin fmu build keeps
# pythonfmu's binary, which runs only inside a Python host
if ! command -v cc >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
  apt-get update -qq >/dev/null 2>&1 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc libc6-dev >/dev/null 2>&1 || echo "install.sh: could not install gcc (the FMUs will run only inside Python hosts)" >&2
fi
# MinGW-w64 for the FMUs' win64 loader (the same fmu_loader.c cross-compiled to binaries/win64/<model>.dll);
# without it, twin fmu build keeps pythonfmu's win64 DLL, which runs only inside a Python host
if ! command -v x86_64-w64-mingw32-gcc >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
  apt-get update -qq >/dev/null 2>&1 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc-mingw-w64-x86-64 >/dev/null 2>&1 || echo "install.sh: could not install gcc-mingw-w64-x86-64 (the win64 binaries stay pythonfmu's DLL)" >&2
fi
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ] && \
   { ! command -v xvfb-run >/dev/null 2>&1 || ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; }; then
  apt-get update -qq >/dev/null 2>&1 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb mesa-vulkan-drivers libvulkan1 >/dev/null 2>&1 || \
    echo "install.sh: could not install xvfb/mesa-vulkan-drivers (the headless viewer test will be skipped)" >&2
fi
python3 -m pip install -q --disable-pip-version-check -c requirements/lock.txt -e ".[test]"
# pyenv puts console scripts behind shims; make sure `twin` has one
if command -v pyenv >/dev/null 2>&1; then pyenv rehash >/dev/null 2>&1 || true; fi
# Foxglove's TypeScript MCAP reader (@mcap/core, zstd) for tests/test_ts_reader.py, at the versions of
# tests/ts_reader/package-lock.json, when npm is there (the test runs `npm ci` itself when they are missing)
if command -v npm >/dev/null 2>&1; then
  (cd tests/ts_reader && npm ci --no-audit --no-fund --loglevel=error >/dev/null) || \
    echo "install.sh: npm ci in tests/ts_reader failed (tests/test_ts_reader.py will try again)" >&2
fi
