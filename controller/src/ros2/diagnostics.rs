//! `/diagnostics` of `navheads-robot node --ros2`: one `diagnostic_msgs/msg/DiagnosticArray` a
//! period, named as `diagnostic_updater` names its tasks (`<node>: <task>`, one hardware id for
//! the node), so `diagnostic_aggregator`'s analyzers (`startswith: navheads_robot`) and
//! `rqt_robot_monitor` group them: one status per input (rate, age, received and refused counts,
//! its limit), the server link (`/healthz`), the motion (the current hold) and the goal.

use super::msg::{DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time};
use super::robot::InputHealth;
use crate::runner::Hold;

/// The goal being run, as the diagnostics report it.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalHealth {
    pub goal_id: String,
    pub instruction: String,
    /// Empty until the server has opened the episode.
    pub episode_id: String,
    pub step: u32,
}

/// Everything one array reports.
#[derive(Debug, Clone)]
pub struct Snapshot<'a> {
    /// The node's name, the prefix of every status name and the hardware id.
    pub node: &'a str,
    pub inputs: &'a [InputHealth],
    /// Messages per second per input over the last period, in the order of `inputs`.
    pub rates_hz: &'a [f64],
    pub server_url: &'a str,
    pub server_alive: bool,
    /// Why the robot is held at zero, during a goal.
    pub hold: Option<Hold>,
    pub goal: Option<GoalHealth>,
    /// Goals waiting to run.
    pub queued: usize,
    /// Action requests that could not be read, and failed writes of any output.
    pub refused_requests: u64,
    pub write_failures: u64,
}

fn kv(key: &str, value: impl ToString) -> KeyValue {
    KeyValue {
        key: key.into(),
        value: value.to_string(),
    }
}

fn seconds(v: Option<f64>) -> String {
    v.map_or_else(|| "none".into(), |s| format!("{s:.3}"))
}

/// The array stamped `stamp`.
pub fn diagnostic_array(s: &Snapshot<'_>, stamp: Time) -> DiagnosticArray {
    let status = |level: u8, task: &str, message: String, values: Vec<KeyValue>| DiagnosticStatus {
        level,
        name: format!("{}: {task}", s.node),
        message,
        hardware_id: s.node.to_string(),
        values,
    };
    let mut out = Vec::with_capacity(s.inputs.len() + 3);
    for (input, rate) in s.inputs.iter().zip(s.rates_hz) {
        let (level, message) = match (input.stale, input.age_s, input.limit_s) {
            (true, None, _) => (
                DiagnosticStatus::ERROR,
                format!("no message on {}", input.topic),
            ),
            (true, Some(age), limit) => (
                DiagnosticStatus::ERROR,
                format!(
                    "stale: last message {age:.1} s ago (limit {} s)",
                    seconds(limit)
                ),
            ),
            (false, None, _) => (
                DiagnosticStatus::WARN,
                format!("no message on {} (not watched)", input.topic),
            ),
            (false, Some(_), _) => (DiagnosticStatus::OK, format!("{rate:.1} Hz")),
        };
        out.push(status(
            level,
            &format!("input {}", input.name),
            message,
            vec![
                kv("topic", &input.topic),
                kv("type", &input.type_name),
                kv("rate_hz", format!("{rate:.2}")),
                kv("age_s", seconds(input.age_s)),
                kv("limit_s", seconds(input.limit_s)),
                kv("received", input.counts.received),
                kv("refused", input.counts.refused),
            ],
        ));
    }
    out.push(status(
        if s.server_alive {
            DiagnosticStatus::OK
        } else {
            DiagnosticStatus::ERROR
        },
        "server",
        if s.server_alive {
            "answering /healthz".into()
        } else {
            "not answering /healthz".into()
        },
        vec![kv("url", s.server_url), kv("alive", s.server_alive)],
    ));
    let (level, message) = match (&s.goal, s.hold) {
        (None, _) => (
            DiagnosticStatus::OK,
            "holding zero between goals".to_string(),
        ),
        (Some(_), Some(hold)) => (DiagnosticStatus::WARN, format!("held at zero: {hold}")),
        (Some(_), None) => (DiagnosticStatus::OK, "driving".to_string()),
    };
    out.push(status(
        level,
        "motion",
        message,
        vec![kv(
            "hold",
            s.hold.map_or_else(|| "none".to_string(), |h| h.to_string()),
        )],
    ));
    let mut values = vec![
        kv("queued", s.queued),
        kv("refused_requests", s.refused_requests),
        kv("write_failures", s.write_failures),
    ];
    let message = match &s.goal {
        None => "idle".to_string(),
        Some(g) => {
            values.extend([
                kv("goal_id", &g.goal_id),
                kv("instruction", &g.instruction),
                kv("episode_id", &g.episode_id),
                kv("step", g.step),
            ]);
            format!("executing goal {}", g.goal_id)
        }
    };
    out.push(status(DiagnosticStatus::OK, "goal", message, values));
    DiagnosticArray {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        status: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::inputs::TopicCounts;

    fn input(name: &'static str, stale: bool, age_s: Option<f64>, watched: bool) -> InputHealth {
        InputHealth {
            name,
            topic: format!("/{name}"),
            type_name: "x/msg/Y".into(),
            counts: TopicCounts {
                received: 40,
                refused: 2,
            },
            age_s,
            limit_s: watched.then_some(0.25),
            stale,
        }
    }

    #[test]
    fn each_input_the_server_the_motion_and_the_goal_get_a_status() {
        let inputs = [
            input("odom", false, Some(0.01), true),
            input("camera", true, None, true),
            input("points", true, Some(1.5), true),
            input("scan", false, None, false),
        ];
        let snap = Snapshot {
            node: "navheads_robot",
            inputs: &inputs,
            rates_hz: &[50.0, 0.0, 0.0, 0.0],
            server_url: "http://127.0.0.1:8080",
            server_alive: false,
            hold: Some(Hold::Stale("camera")),
            goal: Some(GoalHealth {
                goal_id: "ab".into(),
                instruction: "Go.".into(),
                episode_id: "ep".into(),
                step: 3,
            }),
            queued: 1,
            refused_requests: 0,
            write_failures: 0,
        };
        let a = diagnostic_array(&snap, Time { sec: 5, nanosec: 0 });
        let names: Vec<&str> = a.status.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "navheads_robot: input odom",
                "navheads_robot: input camera",
                "navheads_robot: input points",
                "navheads_robot: input scan",
                "navheads_robot: server",
                "navheads_robot: motion",
                "navheads_robot: goal",
            ]
        );
        let levels: Vec<u8> = a.status.iter().map(|s| s.level).collect();
        assert_eq!(levels, [0, 2, 2, 1, 2, 1, 0]);
        assert_eq!(a.status[1].message, "no message on /camera");
        assert_eq!(
            a.status[2].message,
            "stale: last message 1.5 s ago (limit 0.250 s)"
        );
        assert_eq!(a.status[0].message, "50.0 Hz");
        assert!(a.status.iter().all(|s| s.hardware_id == "navheads_robot"));
        assert_eq!(a.status[5].message, "held at zero: camera stale");
        let value = |k: usize, key: &str| {
            a.status[k]
                .values
                .iter()
                .find(|v| v.key == key)
                .map(|v| v.value.clone())
        };
        assert_eq!(value(0, "refused").as_deref(), Some("2"));
        assert_eq!(value(0, "rate_hz").as_deref(), Some("50.00"));
        assert_eq!(value(6, "step").as_deref(), Some("3"));

        let idle = Snapshot {
            goal: None,
            hold: None,
            server_alive: true,
            ..snap
        };
        let a = diagnostic_array(&idle, Time::default());
        assert_eq!(a.status[5].message, "holding zero between goals");
        assert_eq!(
            (a.status[4].level, a.status[6].message.as_str()),
            (0, "idle")
        );
    }
}
