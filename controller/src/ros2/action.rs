//! The action `navheads_msgs/action/NavigateWithInstruction` on DDS: `ros2-client`'s synchronous
//! `ActionServer` (its three services and two topics under `<name>/_action/`, named and typed as
//! `rcl_action` names them) read without blocking from the node's poll, with the bookkeeping of
//! [`super::goals`]. `ros2-client`'s `AsyncActionServer` is not used: it answers a result only
//! once, waits for the `get_result` request inside the call that ends a goal, and selects goals
//! to cancel by stamp exclusively, where `action_msgs/srv/CancelGoal` says inclusively.
//!
//! QoS is `rcl_action`'s: the services and the feedback reliable, volatile, depth 10; the status
//! topic reliable and transient local, depth 1, so a client that joins late (and `rclpy` reads it
//! with that profile) gets the last status array.

use std::cell::Cell;
use std::time::Duration;

use ros2_client::action::{
    ActionServer, ActionServerQosPolicies, CancelGoalRequest, GetResultResponse, GoalId, GoalInfo,
    GoalStatusEnum, SendGoalResponse,
};
use ros2_client::builtin_interfaces::Time;
use ros2_client::dds::rustdds::mio1::{Interest, Registry, Token};
use ros2_client::dds::rustdds::serialization::{
    RepresentationIdentifier, deserialize_from_cdr_with_rep_id, to_writer_with_rep_id,
};
use ros2_client::qos::QosProfile;
use ros2_client::service::ServiceMapping;
use ros2_client::{Name, Node, RmwRequestId};
use serde::Deserialize;

use super::config::{DurabilityKind, QosConfig, ReliabilityKind, resolve};
use super::goals::{Entry, GoalBook};
use super::navigate::{Feedback, Goal, NavResult, action_type};
use super::robot::{Ros2Error, setup};

/// What came in that the node acts on.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionEvent {
    /// A goal was accepted (it is ACCEPTED, waiting to run).
    Accepted(GoalId),
    /// A goal was refused at once, and why.
    Rejected { id: GoalId, reason: String },
    /// A cancel request moved these goals to CANCELING.
    Canceling(Vec<GoalId>),
}

/// `CancelGoal_Request` with its field readable: `ros2-client` keeps it crate-private, so the
/// request is read back from its own CDR (the same bytes, a struct of the same layout).
#[derive(Deserialize)]
struct CancelRequest {
    goal_info: GoalInfo,
}

/// The request's `goal_info`.
fn cancel_target(request: &CancelGoalRequest) -> Option<GoalInfo> {
    let mut bytes = Vec::with_capacity(32);
    to_writer_with_rep_id(&mut bytes, request, RepresentationIdentifier::CDR_LE).ok()?;
    deserialize_from_cdr_with_rep_id::<CancelRequest>(&bytes, RepresentationIdentifier::CDR_LE)
        .ok()
        .map(|(r, _)| r.goal_info)
}

/// Requests taken per service per call at most, so a flood cannot starve the control loop.
const MAX_TAKE: usize = 32;

/// The action server and its goals.
pub struct ActionEndpoint {
    server: ActionServer<Goal, NavResult, Feedback>,
    book: GoalBook<RmwRequestId>,
    /// Requests that could not be read (bad CDR, a framing of another service mapping).
    pub refused: u64,
    /// Answers and topic writes that failed.
    write_failures: Cell<u64>,
}

fn service_qos(depth: usize, durability: DurabilityKind) -> QosProfile {
    QosConfig {
        reliability: ReliabilityKind::Reliable,
        durability,
        depth,
    }
    .profile()
}

impl ActionEndpoint {
    /// The action `name` (resolved in the node's namespace) with `mapping`'s request framing.
    pub fn new(node: &mut Node, name: &str, mapping: ServiceMapping) -> Result<Self, Ros2Error> {
        let parsed = Name::parse(&resolve(node.namespace(), name))
            .map_err(setup(format!("action name {name}")))?;
        let volatile = service_qos(10, DurabilityKind::Volatile);
        let qos = ActionServerQosPolicies {
            goal_service: volatile.clone(),
            result_service: volatile.clone(),
            cancel_service: volatile.clone(),
            feedback_publisher: volatile,
            status_publisher: service_qos(1, DurabilityKind::TransientLocal),
        };
        let server = node
            .create_action_server(mapping, &parsed, &action_type(), qos)
            .map_err(setup(format!("action server {name}")))?;
        let mut endpoint = Self {
            server,
            book: GoalBook::default(),
            refused: 0,
            write_failures: Cell::new(0),
        };
        // Transient local: a client that joins before the first goal reads an empty list.
        endpoint.publish_status();
        Ok(endpoint)
    }

    /// Registers the three services' request readers with `registry`, at tokens `first..first+3`.
    pub fn register(&mut self, registry: &Registry, first: usize) -> std::io::Result<()> {
        registry.register(self.server.goal_server(), Token(first), Interest::READABLE)?;
        registry.register(
            self.server.cancel_server(),
            Token(first + 1),
            Interest::READABLE,
        )?;
        registry.register(
            self.server.result_server(),
            Token(first + 2),
            Interest::READABLE,
        )
    }

    /// One goal.
    pub fn goal(&self, id: &GoalId) -> Option<&Entry> {
        self.book.get(id)
    }

    /// The goals waiting to run, oldest first.
    pub fn accepted(&self) -> Vec<GoalId> {
        self.book.accepted().map(|e| e.id).collect()
    }

    /// Whether `id` is CANCELING.
    pub fn canceling(&self, id: &GoalId) -> bool {
        self.book.canceling(id)
    }

    /// Takes every request that has arrived: goals are checked ([`Goal::validate`]) and accepted
    /// or refused at once, cancel requests applied, results answered when they are known. `now`
    /// is the robot's clock (expiry of finished goals).
    pub fn service(&mut self, now: Duration) -> Vec<ActionEvent> {
        let mut events = Vec::new();
        let mut changed = self.book.expire(now);
        for _ in 0..MAX_TAKE {
            match self.server.receive_goal() {
                Ok(Some((req_id, request))) => {
                    let id = request.goal_id;
                    let stamp = Time::now();
                    let verdict =
                        request
                            .goal
                            .validate()
                            .map_err(|e| e.to_string())
                            .and_then(|()| {
                                self.book
                                    .accept(id, request.goal, stamp)
                                    .map_err(|e| e.to_string())
                            });
                    let accepted = verdict.is_ok();
                    // Status first: a client that sees the answer finds the goal listed.
                    if accepted {
                        self.publish_status();
                    }
                    let answer = SendGoalResponse { accepted, stamp };
                    if self.server.send_goal_response(req_id, answer).is_err() {
                        self.failed();
                    }
                    events.push(match verdict {
                        Ok(()) => ActionEvent::Accepted(id),
                        Err(reason) => ActionEvent::Rejected { id, reason },
                    });
                }
                Ok(None) => break,
                Err(_) => self.refused += 1,
            }
        }
        for _ in 0..MAX_TAKE {
            match self.server.receive_cancel_request() {
                Ok(Some((req_id, request))) => {
                    let Some(target) = cancel_target(&request) else {
                        self.refused += 1;
                        continue;
                    };
                    let answer = self.book.cancel(&target);
                    let ids: Vec<GoalId> =
                        answer.goals_canceling.iter().map(|g| g.goal_id).collect();
                    if !ids.is_empty() {
                        changed = true;
                        events.push(ActionEvent::Canceling(ids));
                    }
                    if self.server.send_cancel_response(req_id, answer).is_err() {
                        self.failed();
                    }
                }
                Ok(None) => break,
                Err(_) => self.refused += 1,
            }
        }
        for _ in 0..MAX_TAKE {
            match self.server.receive_result_request() {
                Ok(Some((req_id, request))) => {
                    if let Some((status, result)) =
                        self.book.result_request(request.goal_id, req_id)
                    {
                        self.answer_result(req_id, status, result);
                    }
                }
                Ok(None) => break,
                Err(_) => self.refused += 1,
            }
        }
        if changed {
            self.publish_status();
        }
        events
    }

    fn answer_result(&mut self, req_id: RmwRequestId, status: GoalStatusEnum, result: NavResult) {
        if self
            .server
            .send_result(req_id, GetResultResponse { status, result })
            .is_err()
        {
            self.failed();
        }
    }

    /// ACCEPTED → EXECUTING; false if a cancel took it first.
    pub fn start(&mut self, id: &GoalId) -> bool {
        let started = self.book.start(id);
        if started {
            self.publish_status();
        }
        started
    }

    /// Ends goal `id` with `status` and `result`, answering the `get_result` requests waiting
    /// for it.
    pub fn finish(
        &mut self,
        id: &GoalId,
        status: GoalStatusEnum,
        result: NavResult,
        now: Duration,
    ) {
        let waiting = self.book.finish(id, status, result.clone(), now);
        self.publish_status();
        for req_id in waiting {
            self.answer_result(req_id, status, result.clone());
        }
    }

    /// Answers and topic writes that failed.
    pub fn write_failures(&self) -> u64 {
        self.write_failures.get()
    }

    fn failed(&self) {
        self.write_failures.set(self.write_failures.get() + 1);
    }

    pub fn feedback(&self, id: GoalId, feedback: Feedback) {
        if self.server.send_feedback(id, feedback).is_err() {
            self.failed();
        }
    }

    fn publish_status(&mut self) {
        if self
            .server
            .send_goal_statuses(self.book.status_array())
            .is_err()
        {
            self.failed();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cancel_request_is_read_back_from_its_own_bytes() {
        // The request's CDR: a 16-byte UUID, then the stamp (sec, nanosec).
        let mut bytes = vec![0u8; 16];
        bytes[0] = 7;
        bytes.extend_from_slice(&12i32.to_le_bytes());
        bytes.extend_from_slice(&500u32.to_le_bytes());
        let (request, used) = deserialize_from_cdr_with_rep_id::<CancelGoalRequest>(
            &bytes,
            RepresentationIdentifier::CDR_LE,
        )
        .unwrap();
        assert_eq!(used, bytes.len());
        let target = cancel_target(&request).unwrap();
        assert_ne!(target.goal_id, GoalId::ZERO);
        assert_eq!(target.stamp, Time::from_nanos(12_000_000_500));
    }
}
