#!/usr/bin/env bash
# The dashboard following a landmark episode of the trained VLA: `navheads serve` with the
# checkpoint on loopback, the demo's landmark mode driving one episode through it (the deviation
# injected, the study's detector raising the alarm by itself, the rollback), then /ui on that
# episode in Debian's Chromium, saved as a PNG.
#
#   scripts/vla-dashboard.sh MODEL_DIR DETECTOR SPLIT:INDEX OUT.png [demo flags...]
#
# e.g. scripts/vla-dashboard.sh lab/models/vla-tiny lab/models/vla-tiny/detector.json test:3 \
#        docs/img/dashboard-vla.png --deviation push --route-landmarks 1 --world-landmarks 1-4
# Needs node with server/tests/ui's packages (`npm ci --prefix server/tests/ui`) and chromium.
# The server binds 127.0.0.1 on a free port and is stopped by its PID.
set -euo pipefail

model=${1:?usage: scripts/vla-dashboard.sh MODEL_DIR DETECTOR SPLIT:INDEX OUT.png [demo flags...]}
detector=${2:?usage: scripts/vla-dashboard.sh MODEL_DIR DETECTOR SPLIT:INDEX OUT.png [demo flags...]}
episode=${3:?usage: scripts/vla-dashboard.sh MODEL_DIR DETECTOR SPLIT:INDEX OUT.png [demo flags...]}
shot=${4:?usage: scripts/vla-dashboard.sh MODEL_DIR DETECTOR SPLIT:INDEX OUT.png [demo flags...]}
shift 4
root=$(cd "$(dirname "$0")/.." && pwd)
cargo build --release --locked -p navheads-server -p navheads-lab --manifest-path "$root/Cargo.toml" >&2
work=$(mktemp -d)
key=dashboard-$RANDOM$RANDOM
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
url="http://127.0.0.1:$port"

"$root/target/release/navheads" serve --model "$model" --bind "127.0.0.1:$port" --api-key "$key" \
    > "$work/serve.log" 2>&1 &
server=$!
trap 'kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; rm -rf "$work"' EXIT

"$root/target/release/navheads-lab" demo --server "$url" --api-key "$key" \
    --vla-episode "$episode" --detector "$detector" --out "$work/demo" "$@"
id=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["episode_id"])' "$work/demo/outcome.json")
NAVHEADS_URL="$url" NAVHEADS_KEY="$key" NAVHEADS_EPISODE="$id" NAVHEADS_SHOT="$(realpath -m "$shot")" \
    node "$root/server/tests/ui/episode-shot.mjs"
