#!/usr/bin/env bash
# Regenerate docs/images/rerun_replay.png from a replay recording, headless (no GPU, no display).
# Needs: chromium (apt-get install -y chromium), node/npm, the project venv with rerun-sdk.
# Usage: docs/rerun_screenshot.sh [RRD] [OUT.png] [TAB_X] [TIME]
set -euo pipefail
cd "$(dirname "$0")/.."
RRD=${1:-runs/quick/replay/rg_seed0.rrd}
OUT=${2:-docs/images/rerun_replay.png}
TAB_X=${3:-209}      # x of the top tab to show: 70 = base iter 0, 209 = rg iter 1, 325 = rg iter 2
TIME=${4:-+25s}      # sim_time to put the cursor at
export RERUN_ANALYTICS=off

TOOLS=${TOOLS_DIR:-/tmp/rerun-screenshot-node}
if [ ! -d "$TOOLS/node_modules/playwright-core" ]; then
  mkdir -p "$TOOLS" && npm install --prefix "$TOOLS" --no-save --silent playwright-core
fi

# Run the real binary (the .venv/bin/rerun wrapper spawns it as a child, which `kill` would miss).
RERUN_BIN=$(.venv/bin/python -c 'import os, rerun_cli; print(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))')
"$RERUN_BIN" --serve-web --bind 127.0.0.1 --port 9876 --web-viewer-port 9090 "$RRD" \
  > /tmp/rerun_serve.log 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 30); do curl -fs http://127.0.0.1:9090/ >/dev/null && break; sleep 1; done

# renderer=webgl: swiftshader's WebGPU rejects rerun's 32 MiB buffers ("createBuffer ... too large").
URL='http://127.0.0.1:9090/?renderer=webgl&url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy'
mkdir -p "$(dirname "$OUT")"
NODE_PATH="$TOOLS/node_modules" node docs/rerun_screenshot.js "$URL" "$OUT" "$TAB_X" "$TIME"
echo "wrote $OUT"
