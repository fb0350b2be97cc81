#!/usr/bin/env bash
# Installs what Tele360 needs on a fresh Debian machine: system packages (Debian's chromium
# for the browser tests, ffmpeg/ffprobe, EGL/Mesa for headless moderngl) and the Python
# package with its test extras. Safe to re-run: it skips what is already there.
# Every step says what it does; any failure stops the script with a message and exit code 1.
set -euo pipefail
cd "$(dirname "$0")/.."
WITH_TESTS="${1:-}"

fail() { echo "install: FAILED: $*" >&2; exit 1; }
step() { echo "install: $*"; }

need_apt=()
command -v ffprobe >/dev/null || need_apt+=(ffmpeg)
ldconfig -p 2>/dev/null | grep -q libEGL.so.1 || need_apt+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
if [ "$WITH_TESTS" = "--tests" ]; then
  command -v chromium >/dev/null || need_apt+=(chromium)
  command -v ip >/dev/null || need_apt+=(iproute2)
  # the shaped-link lab (tests/support/netlab.py) drops packets at random with nft
  command -v nft >/dev/null || need_apt+=(nftables)
  command -v npm >/dev/null || need_apt+=(nodejs npm)
  # the NATS cluster tests (tests/test_nats.py) start nats-server processes (Debian 2.9, JetStream)
  command -v nats-server >/dev/null || need_apt+=(nats-server)
  # the static-host tests (tests/test_publish_browser.py) serve a published folder from nginx
  # (a subprocess with its own config; the package's own service is never started)
  { command -v nginx >/dev/null || [ -x /usr/sbin/nginx ]; } || need_apt+=(nginx)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  step "apt-get update (system packages: ${need_apt[*]})"
  $SUDO apt-get update -qq || fail "apt-get update; check the network and the apt sources"
  step "apt-get install ${need_apt[*]} (a minute or two on a fresh machine)"
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${need_apt[@]}" \
    | grep -E "^(Setting up|E:)" || true
  for p in "${need_apt[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || fail "apt-get did not install $p; run: apt-get install $p"
  done
else
  step "system packages already present"
fi

PY="${PYTHON:-python3}"
extras=""
[ "$WITH_TESTS" = "--tests" ] && extras="[test]"
# torch==2.13.0 (a test extra) is a CPU build on this disk; an unpinned torch would pull a
# multi-GB CUDA build.
step "pip install -e .${extras} with $("$PY" --version 2>&1) (first run: 1-2 minutes)"
log="$(mktemp)"
if ! "$PY" -m pip install --disable-pip-version-check --progress-bar off -e ".${extras}" >"$log" 2>&1; then
  tail -n 30 "$log" >&2
  fail "pip install -e .${extras} (full log: $log)"
fi
grep -E "^(Successfully installed|Requirement already satisfied: tele360)" "$log" | cut -c1-300 || true
rm -f "$log"
"$PY" -c "import viewer_py, server, tele360" || fail "the tele360 package does not import after pip install"
if [ "$WITH_TESTS" = "--tests" ]; then
  # npm tools the interop tests and `tele360 import` (.spz/.sog/...) use: @playcanvas/splat-transform
  # and Khronos's gltf-validator; madge for the JS import-cycle check (tests/test_layers.py); pinned,
  # into the gitignored benchmarks/.node/ (viewer_py/node_tools.py)
  step "npm install @playcanvas/splat-transform, gltf-validator, madge into benchmarks/.node/"
  "$PY" -m viewer_py.node_tools || fail "npm install of the node tools (see the message above)"
fi
step "done"
