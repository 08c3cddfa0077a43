#!/usr/bin/env bash
# `navheads-robot drive --ros2` against an independent DDS implementation: the Python peer
# (tests/ros2_peer/peer.py, on Cyclone DDS from PyPI, pinned below) plays the robot's drivers while
# the real `navheads serve` (embedded tiny model) and the real `navheads-robot` run as processes,
# all on loopback inside a private network namespace that this script creates (`unshare -n`, or
# `unshare -rn` when not root), so no DDS discovery packet reaches the host's interfaces. The
# binaries are the dev-profile ones the tests build (target/debug); the peer prints its figures and
# fails the script on any failed check. scripts/test.sh calls it after the tests; alone:
# `cargo build -p navheads-server -p navheads-controller && scripts/ros2-peer.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."

CYCLONEDDS_VERSION=11.0.1
VENV=target/ros2-peer
SERVER_BIN=target/debug/navheads
ROBOT_BIN=target/debug/navheads-robot
# Bounds the whole scenario; it takes about 40 s on 2 cores.
RUN_LIMIT_S=300

if [ -z "${NAVHEADS_ROS2_NETNS:-}" ]; then
    for bin in "$SERVER_BIN" "$ROBOT_BIN"; do
        if [ ! -x "$bin" ]; then
            echo "ros2-peer: $bin is missing; it is built by the tests (cargo build -p navheads-server -p navheads-controller)" >&2
            exit 1
        fi
    done
    # The network is reachable only out here: install the peer's DDS before entering the namespace.
    if ! "$VENV/bin/python" -c "import cyclonedds, importlib.metadata as m; assert m.version('cyclonedds') == '$CYCLONEDDS_VERSION'" 2>/dev/null; then
        python3 -m venv "$VENV"
        "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "cyclonedds==$CYCLONEDDS_VERSION"
    fi
    if [ "$(id -u)" = 0 ]; then
        exec unshare -n env NAVHEADS_ROS2_NETNS=1 timeout "$RUN_LIMIT_S" "$0" "$@"
    else
        exec unshare -rn env NAVHEADS_ROS2_NETNS=1 timeout "$RUN_LIMIT_S" "$0" "$@"
    fi
fi

# Inside the namespace: only a loopback interface, brought up with multicast for SPDP discovery.
ip link set lo up
ip link set lo multicast on
if ip -o link show | grep -qv ': lo:'; then
    echo "ros2-peer: the namespace has an interface besides lo; refusing to run DDS in it" >&2
    exit 1
fi

WORK="$(mktemp -d)"
SERVER_PID=""
ROBOT_PID=""
cleanup() {
    for pid in "$ROBOT_PID" "$SERVER_PID"; do
        if [ -n "$pid" ]; then
            kill -CONT "$pid" 2>/dev/null || true
            kill -TERM "$pid" 2>/dev/null || true
            wait "$pid" 2>/dev/null || true
        fi
    done
    rm -rf "$WORK"
}
trap cleanup EXIT

"$SERVER_BIN" serve --bind 127.0.0.1:0 --log-dir "$WORK/logs" 2>"$WORK/server.log" &
SERVER_PID=$!
URL=""
for _ in $(seq 600); do
    URL="$(sed -n 's/.*listening on \(http:\/\/[0-9.:]*\).*/\1/p' "$WORK/server.log" | head -1)"
    [ -n "$URL" ] && break
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
        cat "$WORK/server.log" >&2
        echo "ros2-peer: the server exited during start-up" >&2
        exit 1
    fi
    sleep 0.1
done
if [ -z "$URL" ]; then
    echo "ros2-peer: the server did not report its address" >&2
    exit 1
fi

"$ROBOT_BIN" drive --ros2 --server "$URL" \
    --instruction "Walk forward along the corridor and stop at the end." \
    --start-timeout-s 120 --max-duration-s 200 --record "$WORK/drive.mcap" \
    >"$WORK/robot.out" 2>"$WORK/robot.err" &
ROBOT_PID=$!

status=0
"$VENV/bin/python" tests/ros2_peer/peer.py --robot-pid "$ROBOT_PID" --server-pid "$SERVER_PID" \
    --out "$WORK/figures.json" || status=$?

# The peer ended the robot with SIGTERM: it must exit 0 after its last zero Twist and its summary.
robot_status=0
wait "$ROBOT_PID" || robot_status=$?
ROBOT_PID=""
echo "ros2-peer: navheads-robot exited with $robot_status; summary: $(cat "$WORK/robot.out")"
if [ "$robot_status" != 0 ]; then
    cat "$WORK/robot.err" >&2
    status=1
fi
# Its --record file, read back with the PyPI reader: poses and camera frames every tick, the
# answers it acted on, the costmap once a second.
if ! python3 record/tests/read_mcap.py "$WORK/drive.mcap" >"$WORK/drive.json" ||
    ! python3 - "$WORK/drive.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
counts = {c["topic"]: c["count"] for c in r["channels"]}
print("ros2-peer: drive.mcap", counts)
need = ["/navheads/pose", "/navheads/camera", "/navheads/action", "/navheads/costmap"]
assert all(counts.get(t, 0) >= 1 for t in need), counts
assert counts["/navheads/pose"] >= 10 and r["log_time_ordered"], r
PY
then
    echo "ros2-peer: the robot's --record file does not hold the episode" >&2
    status=1
fi
if [ "$status" != 0 ]; then
    echo "ros2-peer: FAILED" >&2
    tail -20 "$WORK/server.log" >&2
fi
exit "$status"
