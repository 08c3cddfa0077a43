"""`navheads-robot node --ros2` from rclpy itself: ROS 2 Jazzy's rclpy on rmw_fastrtps_cpp (PyPI
wheels) with the navheads_msgs interface built from ros/navheads_msgs by ROS 2's own generators,
so the node's default Enhanced service mapping meets the request framing and reply matching of
the RMW that stock ROS 2 installs use. `scripts/ros2-peer.sh rclpy` sets it up and runs it inside
a private network namespace, beside tests/ros2_peer/node_peer.py playing the robot's drivers.

It sends a goal with max_duration_s as `ros2 action send_goal` would (wait_for_server,
send_goal_async with a feedback callback, get_result_async) and checks its feedback and result,
then sends a second goal and cancels it while the robot moves (cancel_goal_async): the cancel
must be accepted, /cmd_vel must be zero within 0.5 s, and the result CANCELED. It prints the
figures (goal accepted -> first motion, cancel -> zero) as JSON and exits 1 on any failed check.
"""

import argparse
import json
import sys
import time

import rclpy
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import Twist
from navheads_msgs.action import NavigateWithInstruction
from rclpy.action import ActionClient
from rclpy.node import Node

MOVING = 0.05
STOP_BOUND_S = 0.5


class Check:
    def __init__(self):
        rclpy.init()
        self.node = Node("navheads_rclpy_check")
        self.client = ActionClient(self.node, NavigateWithInstruction, "navigate_with_instruction")
        self.twists = []
        self.node.create_subscription(Twist, "/cmd_vel", self.on_twist, 10)
        self.failures = []
        self.figures = {}

    def on_twist(self, m):
        self.twists.append((time.time(), m.linear.x, m.angular.z))

    def fail(self, message):
        print(f"rclpy: FAILED: {message}", file=sys.stderr, flush=True)
        self.failures.append(message)

    def spin_until(self, what, predicate, limit_s):
        end = time.time() + limit_s
        while time.time() < end:
            rclpy.spin_once(self.node, timeout_sec=0.01)
            if predicate():
                return True
        self.fail(f"{what} within {limit_s} s")
        return False

    def moving_since(self, t0):
        return any(t > t0 and (abs(v) > MOVING or abs(w) > MOVING) for t, v, w in self.twists[-20:])

    def send(self, instruction, **fields):
        feedback = []
        goal = NavigateWithInstruction.Goal(instruction=instruction, **fields)
        future = self.client.send_goal_async(goal, feedback_callback=lambda m: feedback.append(m.feedback))
        if not self.spin_until(f"the answer to {instruction!r}", future.done, 10.0):
            return None, None, feedback
        handle = future.result()
        if not handle.accepted:
            self.fail(f"{instruction!r} was refused")
            return None, None, feedback
        return handle, time.time(), feedback

    def first_motion(self, t0):
        if not self.spin_until("motion", lambda: self.moving_since(t0), 60.0):
            return None
        return next(t for t, v, w in self.twists if t > t0 and (abs(v) > MOVING or abs(w) > MOVING)) - t0

    def result(self, handle, limit_s):
        future = handle.get_result_async()
        if not self.spin_until("the result", future.done, limit_s):
            return None
        return future.result()

    def run(self, args):
        if not self.client.wait_for_server(timeout_sec=90.0):
            self.fail("wait_for_server: the action server was not found within 90 s")
            return self.report(args)
        print("rclpy: the action server is available", flush=True)
        figures = self.figures
        handle, accepted, feedback = self.send("Walk forward along the corridor.", max_duration_s=4.0)
        if handle:
            figures.setdefault("accepted_to_first_motion_s", []).append(self.first_motion(accepted))
            r = self.result(handle, 30.0)
            if r is not None:
                print(f"rclpy: result {r.status} {r.result.outcome}: {r.result.reason} ({r.result.steps} steps, "
                      f"{r.result.path_length_m:.2f} m)", flush=True)
                if (r.status, r.result.outcome) != (GoalStatus.STATUS_ABORTED, "aborted") or \
                        "max_duration_s" not in r.result.reason or r.result.steps < 1:
                    self.fail(f"the first goal's result: {r}")
            steps = [f for f in feedback if f.step >= 1 and f.action]
            if not feedback or feedback[0].step != 0 or not steps:
                self.fail(f"feedback: {len(feedback)} messages, {len(steps)} with a VLA step")
            figures["feedback"] = {"messages": len(feedback), "with_steps": len(steps)}
        handle, accepted, _ = self.send("Go to the hall.")
        if handle:
            figures["accepted_to_first_motion_s"].append(self.first_motion(accepted))
            self.spin_until("moving a second into the goal", lambda: time.time() > accepted + 1.5 and
                            self.moving_since(time.time() - 0.2), 60.0)
            seen = len(self.twists)
            sent = time.time()
            cancel = handle.cancel_goal_async()
            if self.spin_until("the cancel answer", cancel.done, 10.0):
                c = cancel.result()
                if c.return_code != 0 or len(c.goals_canceling) != 1:
                    self.fail(f"cancel answered {c.return_code} with {len(c.goals_canceling)} goals")
            r = self.result(handle, 30.0)
            if r is not None and (r.status, r.result.outcome) != (GoalStatus.STATUS_CANCELED, "canceled"):
                self.fail(f"the cancelled goal's result: {r}")
            end = time.time() + 1.0
            while time.time() < end:
                rclpy.spin_once(self.node, timeout_sec=0.01)
            zeros = [t for t, v, w in self.twists[seen:] if t >= sent and v == 0.0 and w == 0.0]
            if not zeros:
                self.fail("no zero Twist after the cancel")
            else:
                figures["cancel_to_zero_s"] = zeros[0] - sent
                if zeros[0] - sent > STOP_BOUND_S:
                    self.fail(f"cancel: zero after {zeros[0] - sent:.3f} s")
                late = [(v, w) for t, v, w in self.twists[seen:] if zeros[0] < t < zeros[0] + 1.0 and (v or w)]
                if late:
                    self.fail(f"nonzero Twists after the cancel's zero: {late[:3]}")
        return self.report(args)

    def report(self, args):
        self.figures["failures"] = self.failures
        text = json.dumps(self.figures, indent=2)
        print(text, flush=True)
        with open(args.out, "w") as f:
            f.write(text)
        self.node.destroy_node()
        rclpy.shutdown()
        return 1 if self.failures else 0


def only_loopback():
    """Whether this process sees no network interface but `lo` (a private namespace)."""
    with open("/proc/self/net/dev") as f:
        names = [line.split(":")[0].strip() for line in f.readlines()[2:]]
    return names == ["lo"]


def main():
    if not only_loopback():
        sys.exit("rclpy_client.py: DDS discovery multicasts; run it through scripts/ros2-peer.sh rclpy")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="where the figures go (JSON)")
    args = p.parse_args()
    sys.exit(Check().run(args))


if __name__ == "__main__":
    main()
