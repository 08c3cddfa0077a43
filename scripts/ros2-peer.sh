#!/usr/bin/env bash
# `navheads-robot drive --ros2` and `navheads-robot node --ros2` against an independent DDS
# implementation: the Python peers (tests/ros2_peer/peer.py, the robot's drivers; node_peer.py, the
# drivers and an action client on the wire as rclpy's; Cyclone DDS from PyPI, pinned below) run
# beside the real `navheads serve` (embedded tiny model) and the real `navheads-robot` as
# processes, all on loopback inside a private network namespace that this script creates
# (`unshare -n`, or `unshare -rn` when not root), so no DDS discovery packet reaches the host's
# interfaces. First one `drive` episode; then the node with the Cyclone service mapping (the full
# scenario: a missing camera named, a goal to its result, a preemption, a cancel) and with the
# Enhanced mapping (a goal and a cancel). The binaries are the dev-profile ones the tests build
# (target/debug); the peers print their figures and fail the script on any failed check.
# scripts/test.sh calls it after the tests; alone:
# `cargo build -p navheads-server -p navheads-controller && scripts/ros2-peer.sh [drive] [node]`
# (both parts when none is named).
set -euo pipefail
cd "$(dirname "$0")/.."
PARTS=" ${*:-drive node} "

CYCLONEDDS_VERSION=11.0.1
VENV=target/ros2-peer
SERVER_BIN=target/debug/navheads
ROBOT_BIN=target/debug/navheads-robot
# Bounds the whole run; it takes about 45 s on 2 cores.
RUN_LIMIT_S=480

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

status=0
if [[ "$PARTS" == *" drive "* ]]; then
"$ROBOT_BIN" drive --ros2 --server "$URL" \
    --instruction "Walk forward along the corridor and stop at the end." \
    --start-timeout-s 120 --max-duration-s 200 --record "$WORK/drive.mcap" \
    >"$WORK/robot.out" 2>"$WORK/robot.err" &
ROBOT_PID=$!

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
fi

# The node, against each service mapping; the robot's stdout stays empty and SIGTERM exits 0.
for mapping in cyclone enhanced; do
    [[ "$PARTS" == *" node "* ]] || break
    scenario=short
    [ "$mapping" = cyclone ] && scenario=full
    printf '{"node": {"service_mapping": "%s"}}\n' "$mapping" >"$WORK/node-$mapping.json"
    "$ROBOT_BIN" node --ros2 --config "$WORK/node-$mapping.json" --server "$URL" --start-timeout-s 3 \
        >"$WORK/node-$mapping.out" 2>"$WORK/node-$mapping.err" &
    ROBOT_PID=$!
    node_status=0
    "$VENV/bin/python" tests/ros2_peer/node_peer.py --robot-pid "$ROBOT_PID" --server-pid "$SERVER_PID" \
        --server-url "$URL" --mapping "$mapping" --scenario "$scenario" \
        --out "$WORK/node-$mapping-figures.json" || node_status=$?
    robot_status=0
    wait "$ROBOT_PID" || robot_status=$?
    ROBOT_PID=""
    echo "ros2-peer: navheads-robot node ($mapping) exited with $robot_status"
    if [ "$robot_status" != 0 ] || [ -s "$WORK/node-$mapping.out" ]; then
        echo "ros2-peer: the node must exit 0 on SIGTERM with nothing on stdout" >&2
        node_status=1
    fi
    # What it waited for, in the log as in the status topic.
    wanted="waiting for camera: no message on /camera/color/image_raw (sensor_msgs/msg/Image); on the domain: /camera/image_raw (sensor_msgs/msg/Image)"
    if [ "$scenario" = full ] && ! grep -qF "$wanted" "$WORK/node-$mapping.err"; then
        echo "ros2-peer: the node's log does not say: $wanted" >&2
        node_status=1
    fi
    if [ "$node_status" != 0 ]; then
        cat "$WORK/node-$mapping.err" >&2
        status=1
    fi
done

if [ "$status" != 0 ]; then
    echo "ros2-peer: FAILED" >&2
    tail -20 "$WORK/server.log" >&2
fi
exit "$status"
