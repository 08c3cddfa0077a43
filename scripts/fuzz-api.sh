#!/usr/bin/env bash
# The HTTP contract against an independent fuzzer: Schemathesis (pinned below, from PyPI) runs every
# check and every phase (examples, coverage, fuzzing, stateful) against `navheads serve` as built by
# the test run (target/debug/navheads, the dev profile), on a loopback port, once with an API key and
# once without, with a fixed seed and a bounded number of examples. Then a body over the limit goes
# to the same server from curl and Python's urllib and requests, with and without Content-Length,
# and each must read the 413 JSON. Any failure fails the script. scripts/test.sh calls it after the
# tests; alone: scripts/fuzz-api.sh (after `cargo test -p navheads-server` has built the binary).
#
# Environment: FUZZ_SEED (default 20240611), FUZZ_EXAMPLES (per operation and phase, default 200).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

SCHEMATHESIS_VERSION=4.32.5
SEED="${FUZZ_SEED:-20240611}"
EXAMPLES="${FUZZ_EXAMPLES:-200}"
BIN=target/debug/navheads
VENV=target/schemathesis
KEY="fuzz-$(od -An -N8 -tx1 /dev/urandom | tr -d ' \n')"
# The live event stream stays open while its episode lives, so a request/response fuzzer would
# only wait on it until its timeout; server/tests/http_events.rs tests it as a stream.
EVENTS=episode_events
# The episode list is fuzzed in a run of its own without the stateful phase: in the stateful phase
# its answers (every episode the fuzzer has made) become ids for links inferred from it, and the
# scenarios then spend themselves on those instead of following creation's links through whole
# episodes (5 of 18 links covered with it, 12 of 15 without).
LIST=list_episodes
# Bounds the whole of one Schemathesis run; the two runs take about a minute each on 2 cores.
RUN_LIMIT_S=600

if [ ! -x "$BIN" ]; then
    echo "fuzz-api: $BIN is missing; it is built by the tests (cargo test -p navheads-server)" >&2
    exit 1
fi
if [ ! -x "$VENV/bin/st" ] || [ "$("$VENV/bin/st" --version 2>/dev/null | awk '{print $NF}')" != "$SCHEMATHESIS_VERSION" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "schemathesis==$SCHEMATHESIS_VERSION"
fi

WORK="$(mktemp -d)"
SERVER_PID=""
stop_server() {
    if [ -n "$SERVER_PID" ]; then
        kill -TERM "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
        SERVER_PID=""
    fi
}
trap 'stop_server; rm -rf "$WORK"' EXIT

# Starts the server on a free loopback port with the extra flags given; sets SERVER_PID and URL.
start_server() {
    local log="$WORK/server-$1.log"
    shift
    # Many episodes: the stateful phase opens one per scenario, and refusing them (429) would only
    # hide routes from the fuzzer. A short TTL frees the abandoned ones.
    "$BIN" serve --bind 127.0.0.1:0 --max-episodes 4096 --episode-ttl-s 120 "$@" 2>"$log" &
    SERVER_PID=$!
    URL=""
    for _ in $(seq 600); do
        URL="$(sed -n 's/.*listening on \(http:\/\/[0-9.:]*\).*/\1/p' "$log" | head -1)"
        if [ -n "$URL" ] && curl -sf "$URL/readyz" >/dev/null 2>&1; then
            return 0
        fi
        if ! kill -0 "$SERVER_PID" 2>/dev/null; then
            cat "$log" >&2
            echo "fuzz-api: the server exited during start-up" >&2
            exit 1
        fi
        sleep 0.2
    done
    cat "$log" >&2
    echo "fuzz-api: the server was not ready within 120 s" >&2
    exit 1
}

# One Schemathesis run over every check, with the phases given; extra arguments go to `st run`.
fuzz() {
    local name="$1" phases="$2"
    shift 2
    echo "== Schemathesis $SCHEMATHESIS_VERSION, $name: $phases, seed $SEED, $EXAMPLES examples per operation"
    # In a fresh folder: Schemathesis keeps a cache of past cases in the working directory, and a
    # run must depend on the seed alone, not on what an earlier run left behind.
    mkdir "$WORK/$name"
    (cd "$WORK/$name" && SCHEMATHESIS_HOOKS=fuzz_hooks PYTHONPATH="$ROOT/scripts" \
        timeout "$RUN_LIMIT_S" "$ROOT/$VENV/bin/st" run "$URL/openapi.json" \
        --checks all --phases "$phases" \
        --seed "$SEED" --max-examples "$EXAMPLES" --workers 1 \
        --request-timeout 60 --no-color "$@")
}

ALL=examples,coverage,fuzzing,stateful
start_server with-key --api-key "$KEY"
AUTH=(-H "Authorization: Bearer $KEY")
fuzz with-key "$ALL" "${AUTH[@]}" --exclude-operation-id "$EVENTS" --exclude-operation-id "$LIST"
fuzz with-key-list examples,coverage,fuzzing "${AUTH[@]}" --include-operation-id "$LIST"
"$VENV/bin/python" scripts/oversize_body.py "$URL" "$KEY"
stop_server

start_server open
fuzz open "$ALL" --exclude-operation-id "$EVENTS" --exclude-operation-id "$LIST"
fuzz open-list examples,coverage,fuzzing --include-operation-id "$LIST"
"$VENV/bin/python" scripts/oversize_body.py "$URL"
stop_server
echo "fuzz-api: no failures"
