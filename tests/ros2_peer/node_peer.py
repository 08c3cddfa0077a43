"""The client of `navheads-robot node --ros2`, played by an independent DDS implementation (Cyclone
DDS, PyPI `cyclonedds`), on the wire as rclpy's ActionClient is: the action's three services under
`<name>/_action/` (send_goal, get_result, cancel_goal) and its feedback and status topics, with
the request framing of the service mapping under test (`--mapping cyclone`: rmw_cyclonedds_cpp's
16-byte header, replies matched by it; `--mapping enhanced`: bare requests, as rmw_fastrtps_cpp
frames them). The action's message types are built from ros/navheads_msgs/action/
NavigateWithInstruction.action itself, as rosidl would. scripts/ros2-peer.sh runs it inside a
private network namespace; it also plays the robot's drivers (tests/ros2_peer/peer.py's Peer).

`--scenario full` (Cyclone):
- the camera publishes under /camera/image_raw, not the robot's default, and the LiDAR best effort
  while the robot's sensor_qos asks reliable: the status topic and /diagnostics must name the
  missing /camera/color/image_raw and what the domain offers, and the cloud's QoS mismatch, and a
  goal sent then is aborted after --start-timeout-s with a reason that names them;
- with the camera on its default name, a goal with max_duration_s gets feedback (its start, VLA
  steps with actions) and its result (aborted on the time limit, steps, path length, the episode
  finished on the server); a second get_result for it is answered again; the driven path arrives;
- a second goal is preempted by a third (ABORTED, outcome preempted, naming the third);
- the third is cancelled while the robot moves: zero within 0.5 s and held, CANCELED, its episode
  finished on the server;
- the status array lists every goal's end, and a reader that joins late still gets it;
- SIGTERM gives a last zero Twist.
`--scenario short` (either mapping): a goal to its result, and a cancel. `--scenario drivers`: the
robot's drivers only, for a client of another implementation (tests/ros2_peer/rclpy_client.py).

It prints the figures (goal accepted -> first motion, cancel -> zero) as JSON and exits 1 on any
failed check.
"""

import argparse
import json
import math
import os
import random
import signal
import sys
import time
import types
import urllib.request
from dataclasses import dataclass

from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, int64, sequence, uint8, uint16, uint32, uint64
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from peer import MOVING, STOP_BOUND_S, Header_, Image_, Peer, PointCloud2_, Pose_, Time_, only_loopback

ACTION_FILE = os.path.join(os.path.dirname(__file__), "..", "..", "ros", "navheads_msgs", "action",
                           "NavigateWithInstruction.action")
ACTION = "navigate_with_instruction"
PREFIX = "navheads_msgs::action::dds_::NavigateWithInstruction_"
# GoalStatus values (action_msgs/msg/GoalStatus).
ACCEPTED, EXECUTING, CANCELING, SUCCEEDED, CANCELED, ABORTED = 1, 2, 3, 4, 5, 6


def idl_struct(name, typename, fields):
    """A Cyclone IDL struct class named `typename` with `fields` [(name, type)] in order."""

    def body(ns):
        ns["__annotations__"] = dict(fields)
        ns["__module__"] = __name__

    return dataclass(types.new_class(name, (IdlStruct,), {"typename": typename}, body))


ROS_TYPES = {"string": str, "bool": bool, "int8": int8, "uint8": uint8, "uint16": uint16,
             "int32": int32, "uint32": uint32, "int64": int64, "uint64": uint64,
             "float32": float32, "float64": float64}


def action_sections(path=ACTION_FILE):
    """The .action file's goal, result and feedback fields [(type, name)], constants dropped."""
    sections = [[]]
    for raw in open(path):
        line = raw.split("#")[0].strip()
        if raw.strip() == "---":
            sections.append([])
        elif line and "=" not in line:
            type_name, name = line.split()
            sections[-1].append((type_name, name))
    assert len(sections) == 3, path
    return sections


def cyclone_type(ros_type):
    if ros_type.endswith("[]"):
        return sequence[ROS_TYPES[ros_type[:-2]]]
    return ROS_TYPES[ros_type]


GOAL_FIELDS, RESULT_FIELDS, FEEDBACK_FIELDS = action_sections()
Goal_ = idl_struct("Goal_", PREFIX + "Goal_", [(n, cyclone_type(t)) for t, n in GOAL_FIELDS])
Result_ = idl_struct("Result_", PREFIX + "Result_", [(n, cyclone_type(t)) for t, n in RESULT_FIELDS])
Feedback_ = idl_struct("Feedback_", PREFIX + "Feedback_", [(n, cyclone_type(t)) for t, n in FEEDBACK_FIELDS])


@dataclass
class UUID_(IdlStruct, typename="unique_identifier_msgs::msg::dds_::UUID_"):
    uuid: array[uint8, 16]


@dataclass
class GoalInfo_(IdlStruct, typename="action_msgs::msg::dds_::GoalInfo_"):
    goal_id: UUID_
    stamp: Time_


@dataclass
class GoalStatus_(IdlStruct, typename="action_msgs::msg::dds_::GoalStatus_"):
    goal_info: GoalInfo_
    status: int8


@dataclass
class GoalStatusArray_(IdlStruct, typename="action_msgs::msg::dds_::GoalStatusArray_"):
    status_list: sequence[GoalStatus_]


FeedbackMessage_ = idl_struct("FeedbackMessage_", PREFIX + "FeedbackMessage_",
                              [("goal_id", UUID_), ("feedback", Feedback_)])


@dataclass
class KeyValue_(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus_(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue_]


@dataclass
class DiagnosticArray_(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header_
    status: sequence[DiagnosticStatus_]


@dataclass
class PoseStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header_
    pose: Pose_


@dataclass
class Path_(IdlStruct, typename="nav_msgs::msg::dds_::Path_"):
    header: Header_
    poses: sequence[PoseStamped_]


def services(cyclone):
    """The three services' request and reply types; under Cyclone's framing each starts with the
    16-byte header rmw_cyclonedds_cpp writes (the client's id, a sequence number)."""
    head = [("guid", uint64), ("seq", int64)] if cyclone else []
    srv = "action_msgs::srv::dds_::CancelGoal_"
    return {
        "send_goal": (
            idl_struct("SendGoalRequest", PREFIX + "SendGoal_Request_", head + [("goal_id", UUID_), ("goal", Goal_)]),
            idl_struct("SendGoalReply", PREFIX + "SendGoal_Response_", head + [("accepted", bool), ("stamp", Time_)]),
        ),
        "get_result": (
            idl_struct("GetResultRequest", PREFIX + "GetResult_Request_", head + [("goal_id", UUID_)]),
            idl_struct("GetResultReply", PREFIX + "GetResult_Response_", head + [("status", int8), ("result", Result_)]),
        ),
        "cancel_goal": (
            idl_struct("CancelRequest", srv + "Request_", head + [("goal_info", GoalInfo_)]),
            idl_struct("CancelReply", srv + "Response_", head + [("return_code", int8), ("goals_canceling", sequence[GoalInfo_])]),
        ),
    }


def hex_id(goal_id):
    """A goal id as the robot writes it (the UUID's bytes in hex)."""
    return bytes(goal_id).hex()


class ActionClient:
    """The client side of the action, as rclpy's ActionClient uses the wire."""

    def __init__(self, dp, cyclone):
        self.cyclone = cyclone
        self.guid = random.getrandbits(63)
        self.seq = 0
        # ros2-client's service readers take XCDR1 (CDR) only.
        cdr = Policy.DataRepresentation(use_cdrv0_representation=True)
        reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.Volatile,
                       Policy.History.KeepLast(10), cdr)
        self.latched = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
                           Policy.History.KeepLast(1), cdr)
        self.dp = dp
        self.types = services(cyclone)
        self.writers, self.readers = {}, {}
        for name, (req, rep) in self.types.items():
            base = f"{ACTION}/_action/{name}"
            self.writers[name] = DataWriter(dp, Topic(dp, f"rq/{base}Request", req), qos=reliable)
            self.readers[name] = DataReader(dp, Topic(dp, f"rr/{base}Reply", rep), qos=reliable)
        self.feedback_r = DataReader(dp, Topic(dp, f"rt/{ACTION}/_action/feedback", FeedbackMessage_), qos=reliable)
        self.status_r = self.status_reader()
        self.replies = {name: [] for name in self.types}  # (arrival, reply)
        self.feedback = []  # (arrival, goal hex id, Feedback_)
        self.status = []  # (arrival, {goal hex id: status})

    def status_reader(self):
        return DataReader(self.dp, Topic(self.dp, f"rt/{ACTION}/_action/status", GoalStatusArray_), qos=self.latched)

    def ready(self):
        """Every request writer matched by the server, and its first status read (a transient-local
        sample: the status writer matched us too)."""
        return self.status and all(w.get_matched_subscriptions() for w in self.writers.values())

    def send(self, name, **fields):
        req, _ = self.types[name]
        self.seq += 1
        if self.cyclone:
            fields.update(guid=self.guid, seq=self.seq)
        self.writers[name].write(req(**fields))
        return self.seq

    def poll(self):
        now = time.time()
        for name, reader in self.readers.items():
            for r in reader.take(16):
                if hasattr(r, "accepted") or hasattr(r, "status") or hasattr(r, "return_code"):
                    self.replies[name].append((now, r))
        for m in self.feedback_r.take(64):
            if hasattr(m, "feedback"):
                self.feedback.append((now, hex_id(m.goal_id.uuid), m.feedback))
        for s in self.status_r.take(8):
            if hasattr(s, "status_list"):
                self.status.append((now, {hex_id(g.goal_info.goal_id.uuid): g.status for g in s.status_list}))

    def reply(self, name, seq):
        """The reply to request `seq`: by the echoed header under Cyclone's framing (others' replies,
        e.g. another client's, are skipped as rmw_cyclonedds does); in order otherwise."""
        for k, (t, r) in enumerate(self.replies[name]):
            if not self.cyclone or (r.guid == self.guid and r.seq == seq):
                del self.replies[name][k]
                return t, r
        return None


class NodePeer(Peer):
    def __init__(self, args):
        # The camera first publishes where usb_cam does, not where the robot looks.
        super().__init__(args, camera_topic="rt/camera/image_raw")
        self.client = ActionClient(self.dp, args.mapping == "cyclone")
        reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10))
        latched = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
                      Policy.History.KeepLast(1))
        self.diag_r = DataReader(self.dp, Topic(self.dp, "rt/diagnostics", DiagnosticArray_), qos=reliable)
        self.path_r = DataReader(self.dp, Topic(self.dp, "rt/navheads/driven_path", Path_), qos=latched)
        self.diagnostics = []
        self.paths = []
        self.figures = {}

    def spin_once(self):
        super().spin_once()
        self.client.poll()
        for d in self.diag_r.take(8):
            if hasattr(d, "status"):
                self.diagnostics.append((time.time(), d))
        for p in self.path_r.take(8):
            if hasattr(p, "poses"):
                self.paths.append((time.time(), p))

    # -- the action, as a client uses it ----------------------------------------------------------

    def wait_reply(self, name, seq, what, limit_s):
        box = []

        def arrived():
            if not box:
                r = self.client.reply(name, seq)
                if r is not None:
                    box.append(r)
            return bool(box)

        self.spin_until(what, arrived, limit_s)
        return box[0] if box else None

    def camera_on_default_topic(self):
        self.cam_w = DataWriter(self.dp, Topic(self.dp, "rt/camera/color/image_raw", Image_),
                                qos=Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10)))

    def send_goal(self, instruction, **goal):
        goal_id = [random.getrandbits(8) for _ in range(16)]
        fields = dict(instruction=instruction, heads=[], window=0, patience=0, threshold=0.0, direction="",
                      max_duration_s=0.0)
        fields.update(goal)
        seq = self.client.send("send_goal", goal_id=UUID_(uuid=goal_id), goal=Goal_(**fields))
        sent = time.time()
        answer = self.wait_reply("send_goal", seq, f"the answer to goal {instruction!r}", 10.0)
        if answer is None:
            return None, None
        at, reply = answer
        if not reply.accepted:
            self.fail(f"goal {instruction!r} was refused")
            return None, None
        print(f"peer: goal {hex_id(goal_id)} accepted after {(at - sent) * 1000:.0f} ms", flush=True)
        # As rclpy's send_goal does next: ask for the result at once.
        result_seq = self.client.send("get_result", goal_id=UUID_(uuid=goal_id))
        return {"id": goal_id, "hex": hex_id(goal_id), "accepted_at": at, "result_seq": result_seq}, at

    def result(self, goal, limit_s):
        answer = self.wait_reply("get_result", goal["result_seq"], f"the result of goal {goal['hex']}", limit_s)
        if answer is None:
            return None
        goal["result_at"] = answer[0]
        return answer[1]

    def first_motion_after(self, t0, limit_s=60.0):
        """Seconds from t0 to the first nonzero Twist after it."""
        if not self.spin_until("motion", lambda: any(t > t0 and (abs(v) > MOVING or abs(w) > MOVING)
                                                      for t, v, w in self.twists[-30:]), limit_s):
            return None
        return next(t for t, v, w in self.twists if t > t0 and (abs(v) > MOVING or abs(w) > MOVING)) - t0

    def episode_finished(self, episode_id):
        try:
            with urllib.request.urlopen(f"{self.args.server_url}/v1/episodes/{episode_id}", timeout=5) as r:
                return json.load(r).get("status") == "finished"
        except OSError as e:
            self.fail(f"GET episode {episode_id}: {e}")
            return False

    def check_result(self, goal, result, status, outcome, reason_has=()):
        if result is None:
            return
        r = result.result
        print(f"peer: goal {goal['hex']} ended {result.status} {r.outcome}: {r.reason} "
              f"({r.steps} steps, {r.rollbacks} rollbacks, {r.path_length_m:.2f} m, {r.duration_s:.1f} s)", flush=True)
        if (result.status, r.outcome) != (status, outcome):
            self.fail(f"goal {goal['hex']}: status {result.status} outcome {r.outcome!r}, expected {status} {outcome!r}")
        for text in reason_has:
            if text not in r.reason:
                self.fail(f"goal {goal['hex']}: the reason {r.reason!r} does not name {text!r}")

    def cancel(self, goal):
        """Cancels `goal` while the robot moves; returns seconds from the request to the first zero
        Twist, after checking that zero holds for a second."""
        # Mid-episode: a second into the goal's driving, and moving at that moment.
        self.spin_until("moving before the cancel", self.moving, 60.0)
        self.spin(1.0)
        self.spin_until("moving at the cancel", self.moving, 60.0)
        seen = len(self.twists)
        seq = self.client.send("cancel_goal", goal_info=GoalInfo_(goal_id=UUID_(uuid=goal["id"]),
                                                                 stamp=Time_(sec=0, nanosec=0)))
        sent = time.time()
        answer = self.wait_reply("cancel_goal", seq, "the cancel answer", 10.0)
        if answer:
            reply = answer[1]
            canceling = [hex_id(g.goal_id.uuid) for g in reply.goals_canceling]
            if reply.return_code != 0 or canceling != [goal["hex"]]:
                self.fail(f"cancel answered {reply.return_code} {canceling}")
        self.spin(1.5)
        first_zero = None
        for t, v, w in self.twists[seen:]:
            if t < sent:
                continue
            if first_zero is None and v == 0.0 and w == 0.0:
                first_zero = t
            elif first_zero is not None and t - first_zero < 1.0 and (v != 0.0 or w != 0.0):
                self.fail(f"a nonzero Twist ({v:.3f}, {w:.3f}) after the cancel's zero")
        if first_zero is None:
            self.fail("no zero Twist after the cancel")
            return None
        dt = first_zero - sent
        if dt > STOP_BOUND_S:
            self.fail(f"cancel: zero after {dt:.3f} s (bound {STOP_BOUND_S} s)")
        print(f"peer: cancel -> zero Twist in {dt * 1000:.0f} ms", flush=True)
        return dt

    def wait_for_server(self):
        print(f"peer: waiting for the action server ({self.args.mapping} mapping)", flush=True)
        self.spin_until("the action server (discovery)", self.client.ready, 90.0)
        # As rmw_cyclonedds does before answering, give the reply writers time to match our readers.
        self.spin(1.0)

    # -- scenarios ----------------------------------------------------------------------------------

    def missing_camera(self):
        """The camera under /camera/image_raw, and the LiDAR best effort under a reliable sensor_qos
        (scripts/ros2-peer.sh's config for this scenario): the robot names what it lacks and what
        there is."""
        wanted = "/camera/image_raw (sensor_msgs/msg/Image)"
        mismatch = "offers best effort, volatile QoS that the subscription cannot match"

        def entry(name):
            s = self.status()
            return next((w for w in (s or {}).get("waiting_for", []) if w.get("input") == name), None)

        def named():
            camera, points = entry("camera"), entry("points")
            return (camera and wanted in camera["on_the_domain"] and camera["topic"] == "/camera/color/image_raw"
                    and points and any(mismatch in m and "Ros2Config.sensor_qos asks reliable" in m
                                       for m in points["qos_mismatch"]))

        if self.spin_until("the status topic naming the missing camera, /camera/image_raw and the cloud's QoS",
                           named, 30.0):
            print(f"peer: status names the camera: {entry('camera')}", flush=True)
            print(f"peer: status names the cloud's QoS: {entry('points')['qos_mismatch']}", flush=True)

        def diag_error():
            for _, d in self.diagnostics[-3:]:
                for st in d.status:
                    if st.name == "navheads_robot: input camera" and st.level == 2 and "/camera/color/image_raw" in st.message:
                        return True
            return False

        self.spin_until("/diagnostics reporting the camera input as an error", diag_error, 10.0)
        odom = [st for _, d in self.diagnostics[-1:] for st in d.status if st.name == "navheads_robot: input odom"]
        rate = next((float(v.value) for st in odom for v in st.values if v.key == "rate_hz"), 0.0)
        if not odom or odom[0].level != 0 or rate < 20.0:
            self.fail(f"/diagnostics: odometry should be OK at about 50 Hz, got {odom}")
        self.figures["diagnostics_odom_rate_hz"] = rate
        goal, _ = self.send_goal("Walk to the door.")
        if goal:
            result = self.result(goal, 30.0)
            self.check_result(goal, result, ABORTED, "aborted",
                              ("--start-timeout-s", "/camera/color/image_raw", wanted, mismatch))
        # Now where and as the robot looks.
        self.camera_on_default_topic()
        self.cloud_w = DataWriter(self.dp, Topic(self.dp, "rt/points", PointCloud2_),
                                  qos=Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(5)))

    def goal_to_its_end(self, limit_s):
        goal, accepted = self.send_goal("Walk forward along the corridor and stop at the end.", max_duration_s=limit_s)
        if not goal:
            return None
        first = self.first_motion_after(accepted)
        result = self.result(goal, limit_s + 30.0)
        self.check_result(goal, result, ABORTED, "aborted", ("max_duration_s",))
        mine = [f for _, g, f in self.client.feedback if g == goal["hex"]]
        steps = [f for f in mine if f.step >= 1 and f.action]
        if not mine or mine[0].step != 0 or not steps:
            self.fail(f"feedback of goal {goal['hex']}: {len(mine)} messages, {len(steps)} with a VLA step")
        if result:
            r = result.result
            if r.steps < 1 or r.path_length_m < 0.05 or not r.episode_id:
                self.fail(f"result of goal {goal['hex']}: {r}")
            elif not self.episode_finished(r.episode_id):
                self.fail(f"episode {r.episode_id} is not finished on the server")
            # rcl answers get_result as often as it is asked while it keeps the result.
            seq = self.client.send("get_result", goal_id=UUID_(uuid=goal["id"]))
            again = self.result({**goal, "result_seq": seq}, 10.0)
            if again and (again.status, again.result.reason) != (result.status, r.reason):
                self.fail("a second get_result answered differently")
        return {"goal": goal, "first_motion_s": first, "feedback": len(mine),
                "feedback_steps": len(steps), "result": result}

    def preempt_then_cancel(self):
        second, _ = self.send_goal("Go to the kitchen.")
        if not second:
            return {}
        self.spin_until("moving on the second goal", self.moving, 60.0)
        third, accepted = self.send_goal("Go to the bedroom.")
        if not third:
            return {}
        preempted = self.result(second, 30.0)
        self.check_result(second, preempted, ABORTED, "preempted", (third["hex"],))
        preempt_s = second["result_at"] - accepted if preempted else None
        first = self.first_motion_after(accepted)
        to_zero = self.cancel(third)
        canceled = self.result(third, 30.0)
        self.check_result(third, canceled, CANCELED, "canceled")
        if canceled and canceled.result.episode_id and not self.episode_finished(canceled.result.episode_id):
            self.fail(f"the cancelled episode {canceled.result.episode_id} is not finished on the server")
        return {"second": second, "third": third, "preempting_first_motion_s": first, "cancel_to_zero_s": to_zero,
                "accepted_to_preempted_result_s": preempt_s}

    def check_status_array(self, expected):
        self.spin(0.5)
        last = self.client.status[-1][1] if self.client.status else {}
        got = {g: last.get(g) for g in expected}
        if got != expected:
            self.fail(f"status array {got}, expected {expected}")
        # A reader that joins now still gets the last array (transient local).
        late = self.client.status_reader()
        arrays = []
        end = time.time() + 5.0
        while time.time() < end and not arrays:
            self.spin_once()
            arrays = [s for s in late.take(4) if hasattr(s, "status_list")]
        if not arrays or len(arrays[-1].status_list) < len(expected):
            self.fail("a status reader that joined late got no status array")

    def sigterm(self):
        if self.spin_until("the robot holding zero before SIGTERM", lambda: self.twists, 10.0):
            os.kill(self.args.robot_pid, signal.SIGTERM)
            seen = len(self.twists)
            self.spin(1.5)
            after = self.twists[seen:]
            if after and after[-1][1:] != (0.0, 0.0):
                self.fail(f"after SIGTERM the last Twist was {after[-1]}")

    def run(self):
        a = self.args
        self.wait_for_server()
        figures = self.figures
        figures["mapping"] = a.mapping
        if a.scenario == "full":
            self.missing_camera()
            end = self.goal_to_its_end(6.0)
            c = self.preempt_then_cancel()
            figures["accepted_to_first_motion_s"] = [x for x in (end and end["first_motion_s"],
                                                                 c.get("preempting_first_motion_s")) if x is not None]
            figures["cancel_to_zero_s"] = c.get("cancel_to_zero_s")
            figures["accepted_to_preempted_result_s"] = c.get("accepted_to_preempted_result_s")
            if end:
                figures["feedback"] = {"messages": end["feedback"], "with_steps": end["feedback_steps"]}
            longest = max((p for _, p in self.paths), key=lambda p: len(p.poses), default=None)
            if longest is None or len(longest.poses) < 2 or longest.header.frame_id != "odom":
                self.fail(f"no driven path in the odometry frame ({len(self.paths)} received)")
            else:
                figures["driven_path_poses"] = len(longest.poses)
            if end and c:
                self.check_status_array({end["goal"]["hex"]: ABORTED, c["second"]["hex"]: ABORTED,
                                         c["third"]["hex"]: CANCELED})
        else:
            # The camera where the robot looks from the start.
            self.camera_on_default_topic()
            end = self.goal_to_its_end(4.0)
            goal, accepted = self.send_goal("Go to the hall.")
            first = self.first_motion_after(accepted) if goal else None
            to_zero = self.cancel(goal) if goal else None
            canceled = self.result(goal, 30.0) if goal else None
            if goal:
                self.check_result(goal, canceled, CANCELED, "canceled")
            figures["accepted_to_first_motion_s"] = [x for x in (end and end["first_motion_s"], first) if x is not None]
            figures["cancel_to_zero_s"] = to_zero
        self.sigterm()
        figures["twists"] = len(self.twists)
        figures["failures"] = self.failures
        text = json.dumps(figures, indent=2)
        print(text, flush=True)
        with open(a.out, "w") as f:
            f.write(text)
        return 1 if self.failures else 0


def drivers(args):
    """Only the robot's drivers, the camera on its default topic, until SIGTERM or the time limit:
    for a client of another implementation (tests/ros2_peer/rclpy_client.py)."""
    peer = Peer(args)
    stopped = []
    signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
    end = time.time() + args.duration_s
    while not stopped and time.time() < end:
        peer.spin_once()
    return 0


def main():
    if not only_loopback():
        sys.exit("node_peer.py: DDS discovery multicasts; run it through scripts/ros2-peer.sh, which gives it "
                 "a network namespace of its own (this one has interfaces besides lo)")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", choices=["full", "short", "drivers"], required=True)
    p.add_argument("--robot-pid", type=int)
    p.add_argument("--server-pid", type=int)
    p.add_argument("--server-url")
    p.add_argument("--mapping", choices=["cyclone", "enhanced"])
    p.add_argument("--out", help="where the figures go (JSON)")
    p.add_argument("--duration-s", type=float, default=300.0, help="how long the drivers run at most")
    args = p.parse_args()
    if args.scenario == "drivers":
        sys.exit(drivers(args))
    for flag in ("robot_pid", "server_pid", "server_url", "mapping", "out"):
        if getattr(args, flag) is None:
            p.error(f"--{flag.replace('_', '-')} is needed for --scenario {args.scenario}")
    sys.exit(NodePeer(args).run())


if __name__ == "__main__":
    main()
