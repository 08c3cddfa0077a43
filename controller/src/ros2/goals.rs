//! The action server's book of goals, as `rcl_action` keeps it: each goal's status
//! (ACCEPTED → EXECUTING → CANCELING → a terminal one), its acceptance stamp, its result once it
//! has one, and the `get_result` requests waiting for it. Cancel requests select goals by the
//! rules of `action_msgs/srv/CancelGoal` (by id, by stamp inclusive, or all) and answer with
//! `rcl`'s return codes; a `get_result` for a finished goal is answered at once, as often as it is
//! asked, for [`RESULT_TIMEOUT`] after the goal ended (Humble's `result_timeout`), and one for an
//! unknown goal gets status UNKNOWN, as `rclpy` answers. No DDS here: `super::action` carries the
//! requests and answers.

use std::time::Duration;

use ros2_client::action::{GoalId, GoalInfo, GoalStatusEnum};
use ros2_client::action_msgs::{
    CancelGoalResponse, CancelGoalResponseEnum, GoalStatus, GoalStatusArray,
};
use ros2_client::builtin_interfaces::Time;

use super::navigate::{Goal, NavResult};

/// How long a finished goal's result is kept for `get_result` (Humble's `result_timeout`).
pub const RESULT_TIMEOUT: Duration = Duration::from_secs(15 * 60);
/// Finished goals kept at most, oldest dropped first, whatever their age.
pub const MAX_FINISHED: usize = 64;

/// One goal.
#[derive(Debug, Clone)]
pub struct Entry {
    pub id: GoalId,
    /// When it was accepted (wall time, as `rcl` stamps it).
    pub stamp: Time,
    pub status: GoalStatusEnum,
    pub goal: Goal,
    /// Set when it ends.
    pub result: Option<NavResult>,
    /// When it ended, on the robot's clock.
    ended_at: Option<Duration>,
}

impl Entry {
    /// ACCEPTED or EXECUTING: a cancel request can still take it.
    pub fn cancelable(&self) -> bool {
        matches!(
            self.status,
            GoalStatusEnum::Accepted | GoalStatusEnum::Executing
        )
    }

    /// SUCCEEDED, CANCELED or ABORTED.
    pub fn terminal(&self) -> bool {
        matches!(
            self.status,
            GoalStatusEnum::Succeeded | GoalStatusEnum::Canceled | GoalStatusEnum::Aborted
        )
    }
}

/// The goals, in acceptance order, and the `get_result` requests (their ids `R`) not yet answered.
#[derive(Debug)]
pub struct GoalBook<R> {
    goals: Vec<Entry>,
    waiting: Vec<(GoalId, R)>,
}

impl<R> Default for GoalBook<R> {
    fn default() -> Self {
        Self {
            goals: Vec::new(),
            waiting: Vec::new(),
        }
    }
}

/// A goal id that is already in the book.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("goal {0:?} is already known")]
pub struct Duplicate(pub GoalId);

impl<R> GoalBook<R> {
    /// Accepts `goal` under `id` at `stamp`.
    pub fn accept(&mut self, id: GoalId, goal: Goal, stamp: Time) -> Result<(), Duplicate> {
        if self.get(&id).is_some() {
            return Err(Duplicate(id));
        }
        self.goals.push(Entry {
            id,
            stamp,
            status: GoalStatusEnum::Accepted,
            goal,
            result: None,
            ended_at: None,
        });
        Ok(())
    }

    pub fn get(&self, id: &GoalId) -> Option<&Entry> {
        self.goals.iter().find(|e| e.id == *id)
    }

    fn get_mut(&mut self, id: &GoalId) -> Option<&mut Entry> {
        self.goals.iter_mut().find(|e| e.id == *id)
    }

    /// ACCEPTED → EXECUTING; false if the goal is not ACCEPTED (a cancel took it first).
    pub fn start(&mut self, id: &GoalId) -> bool {
        match self.get_mut(id) {
            Some(e) if e.status == GoalStatusEnum::Accepted => {
                e.status = GoalStatusEnum::Executing;
                true
            }
            _ => false,
        }
    }

    /// The goals waiting to run (ACCEPTED), oldest first.
    pub fn accepted(&self) -> impl Iterator<Item = &Entry> {
        self.goals
            .iter()
            .filter(|e| e.status == GoalStatusEnum::Accepted)
    }

    /// Applies a cancel request: the goals it selects move to CANCELING (they are answered with
    /// the stamps they were accepted at), and the answer is `rcl`'s.
    pub fn cancel(&mut self, request: &GoalInfo) -> CancelGoalResponse {
        let zero_id = request.goal_id == GoalId::ZERO;
        let zero_stamp = request.stamp == Time::ZERO;
        let mut canceling = Vec::new();
        let return_code = if !zero_id && zero_stamp {
            match self.get_mut(&request.goal_id) {
                None => CancelGoalResponseEnum::UnknownGoal,
                Some(e) if !e.cancelable() => CancelGoalResponseEnum::GoalTerminated,
                Some(e) => {
                    e.status = GoalStatusEnum::Canceling;
                    canceling.push(GoalInfo {
                        goal_id: e.id,
                        stamp: e.stamp,
                    });
                    CancelGoalResponseEnum::None
                }
            }
        } else {
            // By stamp (inclusive), plus the id if one is given; all goals when both are zero.
            for e in self.goals.iter_mut().filter(|e| e.cancelable()) {
                let by_stamp = (zero_id && zero_stamp) || (!zero_stamp && e.stamp <= request.stamp);
                if by_stamp || (!zero_id && e.id == request.goal_id) {
                    e.status = GoalStatusEnum::Canceling;
                    canceling.push(GoalInfo {
                        goal_id: e.id,
                        stamp: e.stamp,
                    });
                }
            }
            CancelGoalResponseEnum::None
        };
        CancelGoalResponse {
            return_code,
            goals_canceling: canceling,
        }
    }

    /// Whether `id` is CANCELING.
    pub fn canceling(&self, id: &GoalId) -> bool {
        self.get(id)
            .is_some_and(|e| e.status == GoalStatusEnum::Canceling)
    }

    /// Ends goal `id` with `status` (a terminal one) and `result` at `now` (the robot's clock);
    /// returns the `get_result` requests to answer with it. A goal that has already ended keeps
    /// its first result.
    pub fn finish(
        &mut self,
        id: &GoalId,
        status: GoalStatusEnum,
        result: NavResult,
        now: Duration,
    ) -> Vec<R> {
        let Some(e) = self.get_mut(id) else {
            return Vec::new();
        };
        if e.terminal() {
            return Vec::new();
        }
        e.status = status;
        e.result = Some(result);
        e.ended_at = Some(now);
        let (answer, keep) = std::mem::take(&mut self.waiting)
            .into_iter()
            .partition(|(g, _)| g == id);
        self.waiting = keep;
        answer.into_iter().map(|(_, r)| r).collect()
    }

    /// A `get_result` request for `id`: the answer now if the goal has ended or is unknown
    /// (status UNKNOWN and an empty result), else `None` and the request waits for
    /// [`GoalBook::finish`].
    pub fn result_request(
        &mut self,
        id: GoalId,
        request: R,
    ) -> Option<(GoalStatusEnum, NavResult)> {
        match self.get(&id) {
            None => Some((GoalStatusEnum::Unknown, NavResult::default())),
            Some(Entry {
                result: Some(r),
                status,
                ..
            }) => Some((*status, r.clone())),
            Some(_) => {
                self.waiting.push((id, request));
                None
            }
        }
    }

    /// Forgets finished goals older than [`RESULT_TIMEOUT`] at `now`, and the oldest beyond
    /// [`MAX_FINISHED`]; true if any went (the status array changes).
    pub fn expire(&mut self, now: Duration) -> bool {
        let before = self.goals.len();
        self.goals.retain(|e| {
            e.ended_at
                .is_none_or(|t| now.saturating_sub(t) <= RESULT_TIMEOUT)
        });
        let mut finished = self.goals.iter().filter(|e| e.terminal()).count();
        self.goals.retain(|e| {
            if finished > MAX_FINISHED && e.terminal() {
                finished -= 1;
                false
            } else {
                true
            }
        });
        self.goals.len() != before
    }

    /// Every goal's status, as the status topic carries it.
    pub fn status_array(&self) -> GoalStatusArray {
        GoalStatusArray {
            status_list: self
                .goals
                .iter()
                .map(|e| GoalStatus {
                    goal_info: GoalInfo {
                        goal_id: e.id,
                        stamp: e.stamp,
                    },
                    status: e.status,
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distinct goal ids without a UUID library: a `GoalId` from 16 raw bytes through its CDR form.
    pub(crate) fn id(n: u8) -> GoalId {
        let mut bytes = [0u8; 16];
        bytes[15] = n;
        ros2_client::dds::rustdds::cdr_encoding::from_bytes::<GoalId, byteorder::LittleEndian>(
            &bytes,
        )
        .unwrap()
        .0
    }

    fn t(s: i64) -> Time {
        Time::from_nanos(s * 1_000_000_000)
    }

    fn book() -> GoalBook<u32> {
        let mut b = GoalBook::default();
        for n in 1..=3 {
            b.accept(id(n), Goal::default(), t(i64::from(n))).unwrap();
        }
        b
    }

    fn statuses(b: &GoalBook<u32>) -> Vec<i8> {
        b.status_array()
            .status_list
            .iter()
            .map(|s| s.status as i8)
            .collect()
    }

    #[test]
    fn goals_move_through_their_states_and_duplicates_are_refused() {
        let mut b = book();
        assert_eq!(
            b.accept(id(1), Goal::default(), t(9)),
            Err(Duplicate(id(1)))
        );
        assert!(b.start(&id(1)));
        assert!(!b.start(&id(1)), "only an accepted goal starts");
        assert_eq!(statuses(&b), [2, 1, 1]);
        assert_eq!(
            b.accepted().map(|e| e.id).collect::<Vec<_>>(),
            [id(2), id(3)]
        );
    }

    #[test]
    fn cancel_follows_the_cancel_goal_rules() {
        // One goal by id; again: it is no longer cancelable only once it has ended.
        let mut b = book();
        let r = b.cancel(&GoalInfo {
            goal_id: id(2),
            stamp: Time::ZERO,
        });
        assert_eq!(r.return_code, CancelGoalResponseEnum::None);
        assert_eq!(r.goals_canceling.len(), 1);
        assert_eq!(r.goals_canceling[0].stamp, t(2));
        assert!(b.canceling(&id(2)));
        b.finish(
            &id(2),
            GoalStatusEnum::Canceled,
            NavResult::default(),
            Duration::ZERO,
        );
        let again = b.cancel(&GoalInfo {
            goal_id: id(2),
            stamp: Time::ZERO,
        });
        assert_eq!(again.return_code, CancelGoalResponseEnum::GoalTerminated);
        let unknown = b.cancel(&GoalInfo {
            goal_id: id(9),
            stamp: Time::ZERO,
        });
        assert_eq!(unknown.return_code, CancelGoalResponseEnum::UnknownGoal);

        // By stamp: accepted at or before it (inclusive, unlike ros2-client's own server).
        let mut b = book();
        let r = b.cancel(&GoalInfo {
            goal_id: GoalId::ZERO,
            stamp: t(2),
        });
        assert_eq!(r.goals_canceling.len(), 2);
        assert_eq!(statuses(&b), [3, 3, 1]);
        // By stamp and id together.
        let mut b = book();
        let r = b.cancel(&GoalInfo {
            goal_id: id(3),
            stamp: t(1),
        });
        let ids: Vec<_> = r.goals_canceling.iter().map(|g| g.goal_id).collect();
        assert_eq!(ids, [id(1), id(3)]);
        // All.
        let mut b = book();
        let r = b.cancel(&GoalInfo {
            goal_id: GoalId::ZERO,
            stamp: Time::ZERO,
        });
        assert_eq!(r.goals_canceling.len(), 3);
        // Nothing left to cancel: rcl still answers ERROR_NONE with an empty list.
        let r = b.cancel(&GoalInfo {
            goal_id: GoalId::ZERO,
            stamp: Time::ZERO,
        });
        assert_eq!(
            (r.return_code, r.goals_canceling.len()),
            (CancelGoalResponseEnum::None, 0)
        );
    }

    #[test]
    fn results_wait_for_the_end_and_are_answered_as_often_as_asked() {
        let mut b = book();
        b.start(&id(1));
        assert_eq!(b.result_request(id(1), 10), None);
        assert_eq!(b.result_request(id(1), 11), None);
        assert_eq!(b.result_request(id(2), 12), None);
        let result = NavResult {
            outcome: "stopped".into(),
            steps: 4,
            ..NavResult::default()
        };
        let answer = b.finish(
            &id(1),
            GoalStatusEnum::Succeeded,
            result.clone(),
            Duration::ZERO,
        );
        assert_eq!(
            answer,
            [10, 11],
            "the requests for that goal, not the other's"
        );
        // A second result is ignored; later requests get the first one at once.
        assert!(
            b.finish(
                &id(1),
                GoalStatusEnum::Aborted,
                NavResult::default(),
                Duration::ZERO
            )
            .is_empty()
        );
        for request in [13, 14] {
            let (status, r) = b.result_request(id(1), request).unwrap();
            assert_eq!((status, r), (GoalStatusEnum::Succeeded, result.clone()));
        }
        let (status, r) = b.result_request(id(7), 15).unwrap();
        assert_eq!((status, r), (GoalStatusEnum::Unknown, NavResult::default()));
    }

    #[test]
    fn finished_goals_expire_and_running_ones_stay() {
        let mut b = book();
        b.start(&id(1));
        b.finish(
            &id(2),
            GoalStatusEnum::Aborted,
            NavResult::default(),
            Duration::ZERO,
        );
        assert!(!b.expire(RESULT_TIMEOUT));
        assert!(b.expire(RESULT_TIMEOUT + Duration::from_secs(1)));
        assert_eq!(b.status_array().status_list.len(), 2);
        assert!(b.get(&id(2)).is_none());
        // The cap on finished goals, oldest first.
        let mut b: GoalBook<u32> = GoalBook::default();
        for n in 0..(MAX_FINISHED as u8 + 5) {
            b.accept(id(n), Goal::default(), t(i64::from(n))).unwrap();
            b.finish(
                &id(n),
                GoalStatusEnum::Succeeded,
                NavResult::default(),
                Duration::ZERO,
            );
        }
        assert!(b.expire(Duration::ZERO));
        assert_eq!(b.status_array().status_list.len(), MAX_FINISHED);
        assert!(b.get(&id(4)).is_none() && b.get(&id(5)).is_some());
    }
}
