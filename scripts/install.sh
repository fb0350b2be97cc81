#!/usr/bin/env bash
# Installs what Tele360 needs on a fresh Debian machine: system packages (Debian's chromium
# for the browser tests, ffmpeg/ffprobe, EGL/Mesa for headless moderngl) and the Python
# package with its test extras. Safe to re-run: it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
WITH_TESTS="${1:-}"

need_apt=()
command -v ffprobe >/dev/null || need_apt+=(ffmpeg)
ldconfig -p 2>/dev/null | grep -q libEGL.so.1 || need_apt+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
if [ "$WITH_TESTS" = "--tests" ]; then
  command -v chromium >/dev/null || need_apt+=(chromium)
  command -v ip >/dev/null || need_apt+=(iproute2)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "install: apt-get install ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PY="${PYTHON:-python3}"
if [ "$WITH_TESTS" = "--tests" ]; then
  # torch==2.13.0 is a CPU build here; an unpinned torch would pull a multi-GB CUDA build.
  "$PY" -m pip install -q --disable-pip-version-check -e ".[test]" 2>&1 | grep -v -E "^WARNING: (Location|Running pip)" || true
else
  "$PY" -m pip install -q --disable-pip-version-check -e . 2>&1 | grep -v -E "^WARNING: (Location|Running pip)" || true
fi
"$PY" -c "import viewer_py, server" || { echo "install: the tele360 package did not install" >&2; exit 1; }
