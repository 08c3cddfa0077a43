//! The instruction-following expert and the discrete executor. The expert plans with A*
//! ([`ClearanceMap::plan`]) from the true pose to the route's next approach point and answers in
//! NaVILA's vocabulary (turn 15/30/45°, forward 25/50/75 cm, stop); the executor carries an action
//! out exactly: a turn rotates the pose, a forward move translates it, and a move that would hit
//! something is cut short where the footprint first touches, with a flag.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::train::expert::{ClearanceMap, ExpertConfig};
use navheads_api::{Action, ActionKind};
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::{Pose2, wrap_angle};
use navheads_model::{answer_action, answer_sentence};
use navheads_sim::{Landmark, Polygon, Terrain};

use super::route::{Route, STOP_WITHIN_M};

/// One of NaVILA's discrete actions, as executed here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "amount")]
pub enum Move {
    /// Forward by this many centimetres.
    Forward(u32),
    /// Turn left (counter-clockwise) by this many degrees.
    Left(u32),
    /// Turn right by this many degrees.
    Right(u32),
    Stop,
}

impl Move {
    /// The nine motions NaVILA was trained on (every answer but stop).
    pub const MOTIONS: [Move; 9] = [
        Move::Forward(25),
        Move::Forward(50),
        Move::Forward(75),
        Move::Left(15),
        Move::Left(30),
        Move::Left(45),
        Move::Right(15),
        Move::Right(30),
        Move::Right(45),
    ];

    /// The wire action.
    pub fn action(self) -> Action {
        let (kind, distance_m, angle_deg) = match self {
            Move::Forward(cm) => (ActionKind::Forward, Some(f64::from(cm) / 100.0), None),
            Move::Left(deg) => (ActionKind::TurnLeft, None, Some(f64::from(deg))),
            Move::Right(deg) => (ActionKind::TurnRight, None, Some(f64::from(deg))),
            Move::Stop => (ActionKind::Stop, None, None),
        };
        let mut action = Action {
            kind,
            distance_m,
            angle_deg,
            raw_text: String::new(),
            fallback: false,
        };
        action.raw_text = answer_sentence(&action);
        action
    }

    /// NaVILA's answer sentence for it ([`navheads_model::answer_sentence`]).
    pub fn answer(self) -> String {
        answer_sentence(&self.action())
    }

    /// The move an action stands for (a missing amount is one primitive).
    pub fn from_action(action: &Action) -> Self {
        let round = |x: f64| x.round().max(0.0) as u32;
        match action.kind {
            ActionKind::Stop => Move::Stop,
            ActionKind::Forward => Move::Forward(round(action.distance_or_primitive() * 100.0)),
            ActionKind::TurnLeft => Move::Left(round(action.angle_or_primitive())),
            ActionKind::TurnRight => Move::Right(round(action.angle_or_primitive())),
        }
    }

    /// The move a model's answer text stands for, as NaVILA's evaluation parses it
    /// ([`navheads_model::answer_action`]: text naming no action is one forward primitive).
    pub fn from_answer(text: &str) -> Self {
        Self::from_action(&answer_action(text))
    }
}

/// The discrete executor: the robot's footprint moved exactly by each action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Executor {
    /// Footprint length along the heading (m). Default 1.06 (the simulator's robot).
    pub robot_length_m: f64,
    /// Footprint width (m). Default 0.90.
    pub robot_width_m: f64,
    /// Step of the sweep that finds where a forward move first touches (m). Default 0.05.
    pub sweep_m: f64,
}

impl Default for Executor {
    fn default() -> Self {
        Self {
            robot_length_m: 1.06,
            robot_width_m: 0.90,
            sweep_m: 0.05,
        }
    }
}

impl Executor {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("Executor");
        c.positive("robot_length_m", self.robot_length_m)?;
        c.positive("robot_width_m", self.robot_width_m)?;
        c.positive("sweep_m", self.sweep_m)
    }

    /// The footprint at `pose`.
    pub fn footprint(&self, pose: &Pose2) -> Polygon {
        Polygon::rectangle(
            pose.translation.vector,
            pose.rotation.angle(),
            self.robot_length_m,
            self.robot_width_m,
        )
    }

    /// Distance from the footprint's centre to its corners (m): with this much clearance every
    /// turn on the spot is free.
    pub fn half_diagonal(&self) -> f64 {
        self.robot_length_m.hypot(self.robot_width_m) / 2.0
    }

    /// True when the footprint at `pose` touches an obstacle.
    pub fn collides(&self, terrain: &Terrain, pose: &Pose2) -> bool {
        terrain.overlaps(&self.footprint(pose))
    }

    /// The pose after `mv` from `pose`, and whether it was cut short: a forward move stops at the
    /// last free sweep position before contact; a turn whose footprint would touch is not made.
    pub fn execute(&self, terrain: &Terrain, pose: &Pose2, mv: Move) -> (Pose2, bool) {
        let (p, yaw) = (pose.translation.vector, pose.rotation.angle());
        match mv {
            Move::Stop => (*pose, false),
            Move::Left(deg) | Move::Right(deg) => {
                let sign = if matches!(mv, Move::Left(_)) {
                    1.0
                } else {
                    -1.0
                };
                let turned = Pose2::new(p, wrap_angle(yaw + sign * f64::from(deg).to_radians()));
                if self.collides(terrain, &turned) {
                    (*pose, true)
                } else {
                    (turned, false)
                }
            }
            Move::Forward(cm) => {
                let dir = Vector2::new(yaw.cos(), yaw.sin());
                let total = f64::from(cm) / 100.0;
                let at = |s: f64| Pose2::new(p + dir * s, yaw);
                let steps = (total / self.sweep_m).ceil() as usize;
                let mut free = 0.0;
                for k in 1..=steps {
                    let s = (k as f64 * self.sweep_m).min(total);
                    if self.collides(terrain, &at(s)) {
                        return (at(free), true);
                    }
                    free = s;
                }
                (at(total), false)
            }
        }
    }
}

/// Expert parameters (this project's choices).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlaExpertConfig {
    /// The A* planner; its minimum clearance covers the footprint's 0.70 m half-diagonal.
    /// Default: [`ExpertConfig`] with `min_clearance_m` 0.75.
    pub planner: ExpertConfig,
    /// A passed landmark's approach point counts as reached this close (m). Default 0.5.
    pub reach_m: f64,
    /// Distance along the plan to the steering target (m). Default 1.0.
    pub lookahead_m: f64,
    /// Heading errors up to this go straight (degrees; above half the 15° step, so a turn never
    /// overshoots into the opposite turn). Default 10.
    pub deadband_deg: f64,
    /// Stop once this close to the goal's surface (m), below the 1.0 m success radius.
    /// Default 0.95.
    pub stop_m: f64,
    /// Stop only when the goal's centre is within this of the heading (degrees). Default 25.
    pub face_deg: f64,
}

impl Default for VlaExpertConfig {
    fn default() -> Self {
        Self {
            planner: ExpertConfig {
                min_clearance_m: 0.75,
                ..ExpertConfig::default()
            },
            reach_m: 0.5,
            lookahead_m: 1.0,
            deadband_deg: 10.0,
            stop_m: 0.95,
            face_deg: 25.0,
        }
    }
}

impl VlaExpertConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.planner.validate()?;
        let c = Check("VlaExpertConfig");
        c.positive("reach_m", self.reach_m)?;
        c.positive("lookahead_m", self.lookahead_m)?;
        c.positive("deadband_deg", self.deadband_deg)?;
        c.positive("stop_m", self.stop_m)?;
        c.less("stop_m", self.stop_m, "1.0", STOP_WITHIN_M + 1e-12)?;
        c.positive("face_deg", self.face_deg)
    }
}

/// The expert of one route: the action from any pose, given how many approach points are behind.
#[derive(Debug, Clone)]
pub struct VlaExpert<'a> {
    cfg: &'a VlaExpertConfig,
    terrain: &'a Terrain,
    map: &'a ClearanceMap,
    executor: &'a Executor,
    waypoints: Vec<Vector2<f64>>,
    goal: &'a Landmark,
}

/// The turn that takes out a heading error of `err_deg` (left positive), to the nearest 15°.
fn turn_for(err_deg: f64) -> Move {
    let size = match err_deg.abs() {
        e if e < 22.5 => 15,
        e if e < 37.5 => 30,
        _ => 45,
    };
    if err_deg >= 0.0 {
        Move::Left(size)
    } else {
        Move::Right(size)
    }
}

impl<'a> VlaExpert<'a> {
    /// The expert for `route`, whose goal landmark is `goal`.
    pub fn new(
        cfg: &'a VlaExpertConfig,
        terrain: &'a Terrain,
        map: &'a ClearanceMap,
        executor: &'a Executor,
        route: &Route,
        goal: &'a Landmark,
    ) -> Self {
        Self {
            cfg,
            terrain,
            map,
            executor,
            waypoints: route.waypoints(),
            goal,
        }
    }

    /// The route's approach points.
    pub fn waypoints(&self) -> &[Vector2<f64>] {
        &self.waypoints
    }

    /// The goal landmark.
    pub fn goal(&self) -> &Landmark {
        self.goal
    }

    /// Moves `stage` (the index of the next approach point) past every point now reached.
    pub fn advance(&self, pose: &Pose2, stage: &mut usize) {
        let p = pose.translation.vector;
        while *stage + 1 < self.waypoints.len()
            && (self.waypoints[*stage] - p).norm() < self.cfg.reach_m
        {
            *stage += 1;
        }
    }

    /// Heading error (degrees, left positive) from `pose` toward `target`.
    fn error_deg(pose: &Pose2, target: Vector2<f64>) -> f64 {
        let d = target - pose.translation.vector;
        wrap_angle(d.y.atan2(d.x) - pose.rotation.angle()).to_degrees()
    }

    /// The expert's action at `pose` with approach points `..stage` behind (call
    /// [`Self::advance`] first), and the heading error it steers by (degrees).
    pub fn act(&self, pose: &Pose2, stage: usize) -> (Move, f64) {
        let p = pose.translation.vector;
        let last = stage + 1 >= self.waypoints.len();
        if last && self.goal.distance(p) <= self.cfg.stop_m {
            let err = Self::error_deg(pose, self.goal.center());
            return if err.abs() <= self.cfg.face_deg {
                (Move::Stop, err)
            } else {
                (self.free_turn(pose, err), err)
            };
        }
        let target_wp = self.waypoints[stage.min(self.waypoints.len() - 1)];
        let plan = self
            .map
            .plan(p, target_wp)
            .unwrap_or_else(|| vec![p, target_wp]);
        let remaining = super::route::polyline_length(&plan);
        let target = super::route::point_at(&plan, self.cfg.lookahead_m.min(remaining));
        let err = if (target - p).norm() > 1e-9 {
            Self::error_deg(pose, target)
        } else {
            Self::error_deg(pose, self.goal.center())
        };
        let want = (remaining.min(0.75) / 0.25).round().clamp(1.0, 3.0) as u32 * 25;
        // The longest free move up to `want`, preferring one that ends with room to turn on the
        // spot (clearance above the footprint's half-diagonal), so the expert never drives
        // itself into a pocket it can only wiggle in.
        let room = self.executor.half_diagonal() + 0.02;
        let forward_from = |from: &Pose2| {
            let free: Vec<(u32, Pose2)> = [want, 50, 25]
                .into_iter()
                .filter(|&cm| cm <= want)
                .filter_map(|cm| {
                    let (to, blocked) =
                        self.executor.execute(self.terrain, from, Move::Forward(cm));
                    (!blocked).then_some((cm, to))
                })
                .collect();
            free.iter()
                .find(|(_, to)| self.terrain.clearance(to.translation.vector, room) >= room)
                .or(free.first())
                .map(|&(cm, _)| cm)
        };
        if err.abs() > self.cfg.deadband_deg {
            let turn = self.free_turn(pose, err);
            // A small correction that would face a blocked move is skipped while the move ahead is
            // free (otherwise the expert would turn back and forth in front of a corner).
            let (turned, _) = self.executor.execute(self.terrain, pose, turn);
            if err.abs() < 37.5
                && forward_from(&turned).is_none()
                && let Some(cm) = forward_from(pose)
            {
                return (Move::Forward(cm), err);
            }
            return (turn, err);
        }
        let free = forward_from(pose);
        match free {
            Some(cm) => (Move::Forward(cm), err),
            None => (self.unblock(pose, err), err),
        }
    }

    /// Blocked straight ahead: the smallest turn (the plan's side first) after which a 25 cm move
    /// is free, else a 45° turn to the plan's side.
    fn unblock(&self, pose: &Pose2, err_deg: f64) -> Move {
        let left_first = err_deg >= 0.0;
        let side = |l: bool, d: u32| if l { Move::Left(d) } else { Move::Right(d) };
        [15, 30, 45]
            .into_iter()
            .flat_map(|d| [side(left_first, d), side(!left_first, d)])
            .find(|&turn| {
                let (turned, blocked) = self.executor.execute(self.terrain, pose, turn);
                !blocked
                    && !self
                        .executor
                        .execute(self.terrain, &turned, Move::Forward(25))
                        .1
            })
            .unwrap_or_else(|| self.free_turn(pose, if left_first { 45.0 } else { -45.0 }))
    }

    /// The turn for `err_deg` if the footprint can make it, else the largest smaller turn to
    /// the same side that it can, else 25 cm ahead to get room, else the other way (facing more
    /// than 90° away: the other way first), else the turn anyway (the executor flags it).
    fn free_turn(&self, pose: &Pose2, err_deg: f64) -> Move {
        let wanted = turn_for(err_deg);
        let (left, size) = match wanted {
            Move::Left(d) => (true, d),
            Move::Right(d) => (false, d),
            _ => return wanted,
        };
        let side = |l: bool, d: u32| if l { Move::Left(d) } else { Move::Right(d) };
        let same: Vec<Move> = [45, 30, 15]
            .into_iter()
            .filter(|&d| d <= size)
            .map(|d| side(left, d))
            .collect();
        let other = [45, 30, 15].map(|d| side(!left, d));
        // Facing away, turning the other way is hardly longer, and small turns to the blocked side
        // would only swing back and forth.
        let order: Vec<Move> = if err_deg.abs() >= 90.0 {
            [&same[..1], &other[..], &same[1..], &[Move::Forward(25)]].concat()
        } else {
            [&same[..], &[Move::Forward(25)], &other[..]].concat()
        };
        order
            .into_iter()
            .find(|&mv| !self.executor.execute(self.terrain, pose, mv).1)
            .unwrap_or(wanted)
    }
}

/// The planner the expert uses in `terrain`.
pub fn clearance_map(
    terrain: &Terrain,
    cfg: &VlaExpertConfig,
) -> Result<ClearanceMap, ConfigError> {
    ClearanceMap::new(terrain, cfg.planner.clone())
}
