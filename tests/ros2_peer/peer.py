"""The robot, played by an independent DDS implementation (Cyclone DDS, PyPI `cyclonedds`), for
`navheads-robot drive --ros2`. scripts/ros2-peer.sh runs it inside a private network namespace.

It publishes what a Scout Mini's drivers publish, under the standard ROS 2 type names: odometry
(50 Hz), a LiDAR point cloud in the sensor frame (10 Hz: two walls beside the start) and camera
frames (rgb8, 10 Hz). It integrates every Twist it receives into its pose, as a base would, and
checks that:

- the robot drives toward each forward subgoal (the status topic names it in the odometry frame);
- odometry stopping, the point cloud stopping, the camera stopping, and the server freezing
  (SIGSTOP) each bring /cmd_vel to zero within 0.5 s, held until the input is back;
- a message that does not decode (a bogus CDR body under the Odometry type name, a cloud whose
  data is shorter than its layout) is counted and skipped, and the robot keeps driving;
- the OccupancyGrid is valid (128 x 128 at 0.05 m in base_link, values in -1..100) and its occupied
  cells lie on the walls;
- SIGTERM makes the robot publish a last zero Twist.

It prints the figures (odometry-to-Twist latency, time to zero per fault) as JSON and exits 1 on
any failed check.
"""

import argparse
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass

from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


# The ROS 2 messages, under the DDS type names ROS 2 gives them (package::msg::dds_::Name_).
@dataclass
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_
    frame_id: str


@dataclass
class Point_(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion_(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose_(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point_
    orientation: Quaternion_


@dataclass
class PoseWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose_
    covariance: array[float64, 36]


@dataclass
class Vector3_(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist_(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3_
    angular: Vector3_


@dataclass
class TwistWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist_
    covariance: array[float64, 36]


@dataclass
class Odometry_(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header_
    child_frame_id: str
    pose: PoseWithCovariance_
    twist: TwistWithCovariance_


@dataclass
class BogusOdometry_(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    """Same type name, a body far too short to be an Odometry: it must fail to decode."""

    garbage: uint8


@dataclass
class PointField_(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2_(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header_
    height: uint32
    width: uint32
    fields: sequence[PointField_]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class Image_(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header_
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class MapMetaData_(IdlStruct, typename="nav_msgs::msg::dds_::MapMetaData_"):
    map_load_time: Time_
    resolution: float32
    width: uint32
    height: uint32
    origin: Pose_


@dataclass
class OccupancyGrid_(IdlStruct, typename="nav_msgs::msg::dds_::OccupancyGrid_"):
    header: Header_
    info: MapMetaData_
    data: sequence[int8]


@dataclass
class String_(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


LIDAR_HEIGHT_M = 0.63  # the robot's default points_mount
ODOM_PERIOD_S = 0.02
CLOUD_PERIOD_S = 0.1
CAMERA_PERIOD_S = 0.1
BASE_CMD_TIMEOUT_S = 0.5  # a base stops on its own after this without a command
STOP_BOUND_S = 0.5  # zero within 0.5 s of a fault (controller/README.md, diff_drive_controller's cmd_vel_timeout)
OUTAGE_S = 1.2  # how long each input is withheld
MOVING = 0.05  # |v| (m/s) or |omega| (rad/s) above this counts as moving


def stamp(t):
    sec = math.floor(t)
    return Time_(sec=sec, nanosec=min(int((t - sec) * 1e9), 999_999_999))


def walls():
    """Two walls 2.5 m either side of the start, 8 m long, 0.2-1.0 m high: world points."""
    pts = []
    for side in (-2.5, 2.5):
        for k in range(161):
            x = -3.0 + 0.05 * k
            for z in (0.3, 0.6, 0.9):
                pts.append((x, side, z))
    return pts


class Peer:
    def __init__(self, args, camera_topic="rt/camera/color/image_raw"):
        self.args = args
        self.failures = []
        self.dp = DomainParticipant(0)
        # A second participant for the bogus writer: one participant cannot hold two types under
        # the same topic name.
        self.dp_bogus = DomainParticipant(0)
        reliable = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10))
        best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5))
        latched = Qos(
            Policy.Reliability.Reliable(duration(milliseconds=100)),
            Policy.Durability.TransientLocal,
            Policy.History.KeepLast(1),
        )
        # Drivers differ: the base's odometry reliable, the LiDAR best effort (SensorDataQoS), the
        # camera reliable; the robot's best-effort readers must match them all.
        self.odom_w = DataWriter(self.dp, Topic(self.dp, "rt/odom", Odometry_), qos=reliable)
        self.bogus_w = DataWriter(self.dp_bogus, Topic(self.dp_bogus, "rt/odom", BogusOdometry_), qos=reliable)
        self.cloud_w = DataWriter(self.dp, Topic(self.dp, "rt/points", PointCloud2_), qos=best_effort)
        self.cam_w = DataWriter(self.dp, Topic(self.dp, camera_topic, Image_), qos=reliable)
        self.twist_r = DataReader(self.dp, Topic(self.dp, "rt/cmd_vel", Twist_), qos=reliable)
        self.status_r = DataReader(self.dp, Topic(self.dp, "rt/navheads/status", String_), qos=reliable)
        self.grid_r = DataReader(self.dp, Topic(self.dp, "rt/navheads/costmap", OccupancyGrid_), qos=latched)

        self.x = self.y = self.yaw = 0.0
        self.cmd = (0.0, 0.0)
        self.cmd_at = None
        self.twists = []  # (arrival time, v, omega)
        self.statuses = []  # (arrival time, dict)
        self.grids = []  # (arrival time, OccupancyGrid_)
        self.poses = []  # (time, x, y, yaw) at every integration step
        self.walls = walls()
        self.paused = set()
        self.frame_k = 0
        self.last = {"odom": 0.0, "cloud": 0.0, "camera": 0.0}
        self.last_sent = {}
        self.last_integrated = time.time()

    # -- the simulated base and sensors ---------------------------------------------------------

    def integrate(self, now):
        dt = now - self.last_integrated
        self.last_integrated = now
        v, w = self.cmd
        if self.cmd_at is None or now - self.cmd_at > BASE_CMD_TIMEOUT_S:
            v, w = 0.0, 0.0
        self.x += v * math.cos(self.yaw) * dt
        self.y += v * math.sin(self.yaw) * dt
        self.yaw = math.atan2(math.sin(self.yaw + w * dt), math.cos(self.yaw + w * dt))
        self.poses.append((now, self.x, self.y, self.yaw))

    def odometry(self, now):
        zero = [0.0] * 36
        return Odometry_(
            header=Header_(stamp=stamp(now), frame_id="odom"),
            child_frame_id="base_link",
            pose=PoseWithCovariance_(
                pose=Pose_(
                    position=Point_(x=self.x, y=self.y, z=0.0),
                    orientation=Quaternion_(x=0.0, y=0.0, z=math.sin(self.yaw / 2), w=math.cos(self.yaw / 2)),
                ),
                covariance=zero,
            ),
            twist=TwistWithCovariance_(
                twist=Twist_(linear=Vector3_(x=self.cmd[0], y=0.0, z=0.0), angular=Vector3_(x=0.0, y=0.0, z=self.cmd[1])),
                covariance=zero,
            ),
        )

    def cloud(self, now, truncated=False):
        """The walls in the LiDAR frame: x, y, z float32 then an intensity, 16-byte points."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        data = bytearray()
        n = 0
        for wx, wy, wz in self.walls:
            dx, dy = wx - self.x, wy - self.y
            bx, by = c * dx + s * dy, -s * dx + c * dy
            if bx * bx + by * by > 100.0:
                continue
            data += bytes(memoryview(array_f32([bx, by, wz - LIDAR_HEIGHT_M, 1.0])))
            n += 1
        fields = [
            PointField_(name=name, offset=4 * k, datatype=7, count=1)
            for k, name in enumerate(("x", "y", "z", "intensity"))
        ]
        if truncated:
            data = data[: len(data) // 2]
        return PointCloud2_(
            header=Header_(stamp=stamp(now), frame_id="lidar"),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * n,
            data=bytes(data),
            is_dense=True,
        )

    def image(self, now):
        w, h = 96, 72
        self.frame_k += 1
        row = bytes((3 * x + self.frame_k) % 256 for x in range(3 * w))
        return Image_(
            header=Header_(stamp=stamp(now), frame_id="camera"),
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * w,
            data=row * h,
        )

    def spin_once(self):
        now = time.time()
        self.integrate(now)
        for kind, period, write in (
            ("odom", ODOM_PERIOD_S, lambda: self.odom_w.write(self.odometry(now))),
            ("cloud", CLOUD_PERIOD_S, lambda: self.cloud_w.write(self.cloud(now))),
            ("camera", CAMERA_PERIOD_S, lambda: self.cam_w.write(self.image(now))),
        ):
            if kind not in self.paused and now - self.last[kind] >= period:
                write()
                self.last[kind] = now
                self.last_sent[kind] = now
        for t in self.twist_r.take(64):
            # A writer that goes away (the robot exiting) shows up as an invalid sample.
            if not isinstance(t, Twist_):
                continue
            arrived = time.time()
            self.cmd = (t.linear.x, t.angular.z)
            self.cmd_at = arrived
            self.twists.append((arrived, t.linear.x, t.angular.z))
        for s in self.status_r.take(64):
            if isinstance(s, String_):
                self.statuses.append((time.time(), json.loads(s.data)))
        for g in self.grid_r.take(4):
            if isinstance(g, OccupancyGrid_):
                self.grids.append((time.time(), g))
        time.sleep(0.001)

    def spin(self, seconds):
        end = time.time() + seconds
        while time.time() < end:
            self.spin_once()

    def spin_until(self, what, predicate, limit_s):
        end = time.time() + limit_s
        while time.time() < end:
            self.spin_once()
            if predicate():
                return True
        self.fail(f"{what} within {limit_s} s")
        return False

    def fail(self, message):
        print(f"peer: FAILED: {message}", file=sys.stderr, flush=True)
        self.failures.append(message)

    # -- checks -----------------------------------------------------------------------------------

    def moving(self):
        return self.twists and time.time() - self.twists[-1][0] < 0.2 and (
            abs(self.twists[-1][1]) > MOVING or abs(self.twists[-1][2]) > MOVING
        )

    def status(self):
        return self.statuses[-1][1] if self.statuses else None

    def outage(self, name, stop, resume, reference):
        """Withholds an input while the robot moves; returns the seconds from the last message (or
        the freeze) to the first zero Twist, after checking that zero then holds."""
        if not self.spin_until(f"moving before the {name} outage", self.moving, 60.0):
            return None
        stop()
        t0 = reference()
        first_zero = None
        end = time.time() + OUTAGE_S
        seen = len(self.twists)
        while time.time() < end:
            self.spin_once()
            for t, v, w in self.twists[seen:]:
                if first_zero is None and v == 0.0 and w == 0.0:
                    first_zero = t
                elif first_zero is not None and (v != 0.0 or w != 0.0):
                    self.fail(f"{name} outage: a nonzero Twist ({v:.3f}, {w:.3f}) after zero")
            seen = len(self.twists)
        resume()
        if first_zero is None:
            self.fail(f"{name} outage: no zero Twist within {OUTAGE_S} s")
            return None
        dt = first_zero - t0
        if dt > STOP_BOUND_S:
            self.fail(f"{name} outage: zero after {dt:.3f} s (bound {STOP_BOUND_S} s)")
        holds = [s["hold"] for _, s in self.statuses[-12:] if s.get("hold")]
        print(f"peer: {name} withheld: zero Twist {dt * 1000:.0f} ms after the last message; holds {sorted(set(holds))}", flush=True)
        return dt

    def pause(self, kind):
        def stop():
            self.paused.add(kind)

        def resume():
            self.paused.discard(kind)

        return stop, resume, lambda: self.last_sent[kind]

    def check_subgoals(self):
        """Each forward subgoal seen for a second or more: the robot got closer to it, and some
        were reached."""
        pose_at = {}
        by_goal = {}
        for t, s in self.statuses:
            if s.get("subgoal") and s.get("pose") and not s.get("hold"):
                key = tuple(round(c, 4) for c in s["subgoal"])
                d = math.dist(s["pose"][:2], s["subgoal"])
                by_goal.setdefault(key, []).append((t, d))
        reached = 0
        approached = 0
        for goal, track in by_goal.items():
            if track[-1][0] - track[0][0] < 1.0:
                continue
            start, best = track[0][1], min(d for _, d in track)
            if best < start - 0.1 or best < 0.2:
                approached += 1
            else:
                self.fail(f"subgoal {goal}: from {start:.2f} m the robot came no closer than {best:.2f} m")
            reached += best < 0.2
        if approached == 0:
            self.fail("no forward subgoal was driven for a second or more")
        return {"subgoals_driven": approached, "subgoals_reached": reached}

    def check_grid(self):
        if not self.grids:
            self.fail("no OccupancyGrid received")
            return {}
        occupied_total = on_wall = 0
        for arrived, g in self.grids[-5:]:
            info = g.info
            ok = (
                info.width == 128
                and info.height == 128
                and abs(info.resolution - 0.05) < 1e-6
                and len(g.data) == 128 * 128
                and all(-1 <= v <= 100 for v in g.data)
                and g.header.frame_id == "base_link"
                and abs(info.origin.position.x + 3.2) < 1e-6
                and abs(info.origin.position.y + 3.2) < 1e-6
            )
            if not ok:
                self.fail(f"invalid OccupancyGrid: {info} frame {g.header.frame_id!r} {len(g.data)} cells")
                continue
            # The robot's pose at the grid's stamp, from this peer's own history.
            t = g.header.stamp.sec + g.header.stamp.nanosec * 1e-9
            _, px, py, pyaw = min(self.poses, key=lambda p: abs(p[0] - t))
            c, s = math.cos(pyaw), math.sin(pyaw)
            for k, v in enumerate(g.data):
                if v < 50:
                    continue
                row, col = divmod(k, 128)
                bx = info.origin.position.x + (col + 0.5) * info.resolution
                by = info.origin.position.y + (row + 0.5) * info.resolution
                wx, wy = px + c * bx - s * by, py + s * bx + c * by
                occupied_total += 1
                on_wall += abs(abs(wy) - 2.5) < 0.3 and -3.3 < wx < 5.3
        if occupied_total == 0:
            self.fail("the OccupancyGrid shows no obstacle, though the walls are within 3.2 m")
        elif on_wall < 0.9 * occupied_total:
            self.fail(f"only {on_wall} of {occupied_total} occupied cells lie on the walls")
        return {"grids": len(self.grids), "occupied_cells_checked": occupied_total, "on_walls": on_wall}

    def latency(self):
        """Odometry stamp to the arrival of the Twist computed from it: each status names the stamp
        of the odometry its tick used, and is published right after that tick's Twist."""
        lat = []
        k = 0
        for t_status, s in self.statuses:
            if s.get("hold") or s.get("odom_stamp_s") is None:
                continue
            while k + 1 < len(self.twists) and self.twists[k + 1][0] <= t_status:
                k += 1
            if k < len(self.twists) and self.twists[k][0] <= t_status and t_status - self.twists[k][0] < 0.05:
                lat.append(self.twists[k][0] - s["odom_stamp_s"])
        if not lat:
            self.fail("no Twist could be matched to its odometry")
            return {}
        lat.sort()
        q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] * 1000
        return {"samples": len(lat), "median_ms": q(0.5), "p90_ms": q(0.9), "max_ms": lat[-1] * 1000}

    def run(self):
        a = self.args
        print("peer: waiting for the robot's first Twist", flush=True)
        self.spin_until("a first Twist from the robot (discovery)", lambda: self.twists, 90.0)
        self.spin_until("the episode's first status", lambda: self.statuses, 90.0)
        figures = {"time_to_zero_s": {}}
        # Drive a while, then each fault in turn.
        self.spin_until("a forward subgoal", lambda: self.status() and self.status().get("subgoal"), 60.0)
        self.spin(4.0)
        for name, (stop, resume, ref) in (
            ("odometry", self.pause("odom")),
            ("points", self.pause("cloud")),
            ("camera", self.pause("camera")),
        ):
            figures["time_to_zero_s"][name] = self.outage(name, stop, resume, ref)
            self.spin(1.0)
        frozen = {}

        def freeze():
            os.kill(a.server_pid, signal.SIGSTOP)
            frozen["at"] = time.time()

        figures["time_to_zero_s"]["server"] = self.outage(
            "server", freeze, lambda: os.kill(a.server_pid, signal.SIGCONT), lambda: frozen["at"]
        )
        # Undecodable input: counted, skipped, and the robot goes on.
        before = self.status()["inputs"]
        for _ in range(3):
            self.bogus_w.write(BogusOdometry_(garbage=7))
            self.cloud_w.write(self.cloud(time.time(), truncated=True))
            self.spin(0.05)
        self.spin(1.0)
        after = self.status()["inputs"]
        refused = {k: after[k]["refused"] - before[k]["refused"] for k in ("odom", "points")}
        if refused["odom"] < 1 or refused["points"] < 1:
            self.fail(f"undecodable messages not counted as refused: {refused}")
        figures["refused"] = refused
        self.spin_until("moving again after the undecodable messages", self.moving, 60.0)

        figures.update(self.check_subgoals())
        figures["grid"] = self.check_grid()
        figures["latency"] = self.latency()

        # SIGTERM while moving: the last Twist must be zero.
        if self.spin_until("moving before SIGTERM", self.moving, 60.0):
            os.kill(a.robot_pid, signal.SIGTERM)
            killed = time.time()
            seen = len(self.twists)
            self.spin(1.5)
            after_kill = self.twists[seen:]
            if not after_kill or after_kill[-1][1:] != (0.0, 0.0):
                self.fail(f"after SIGTERM the last Twist was {after_kill[-1:] or 'none'}, not zero")
            else:
                first_zero = next(t for t, v, w in after_kill if v == 0.0 and w == 0.0)
                figures["time_to_zero_s"]["sigterm"] = first_zero - killed
        figures["twists"] = len(self.twists)
        figures["statuses"] = len(self.statuses)
        figures["failures"] = self.failures
        text = json.dumps(figures, indent=2)
        print(text, flush=True)
        with open(a.out, "w") as f:
            f.write(text)
        return 1 if self.failures else 0


def array_f32(values):
    import array as pyarray

    a = pyarray.array("f", values)
    if sys.byteorder != "little":
        a.byteswap()
    return a


def only_loopback():
    """Whether this process sees no network interface but `lo` (a private namespace). Read from
    /proc/self/net, which follows the process's namespace (/sys/class/net follows sysfs's mount)."""
    with open("/proc/self/net/dev") as f:
        names = [line.split(":")[0].strip() for line in f.readlines()[2:]]
    return names == ["lo"]


def main():
    if not only_loopback():
        sys.exit("peer.py: DDS discovery multicasts; run it through scripts/ros2-peer.sh, which gives it "
                 "a network namespace of its own (this one has interfaces besides lo)")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot-pid", type=int, required=True)
    p.add_argument("--server-pid", type=int, required=True)
    p.add_argument("--out", required=True, help="where the figures go (JSON)")
    sys.exit(Peer(p.parse_args()).run())


if __name__ == "__main__":
    main()
