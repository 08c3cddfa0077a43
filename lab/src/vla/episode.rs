//! Episodes: a world, a route and its instruction, then up to `max_steps` discrete actions from
//! the start pose, each step recorded as a pose, the expert's answer from that pose (the label),
//! the action actually executed and the ground truth the attention study needs. Who drives is a
//! [`Policy`]: the expert, the expert with DART-style noise, or a [`Learner`] mixed with the
//! expert (DAgger with β). A [`Deviation`] forces a wrong turn or pushes the robot off the route.

use image::RgbImage;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::{Pose2, wrap_angle};
use navheads_sim::landmarks::DEFAULT_IMAGE_SIZE;
use navheads_sim::{Camera, Landmark, LandmarkConfig, LandmarkWorld};

use super::expert::{Executor, Move, VlaExpert, VlaExpertConfig, clearance_map};
use super::route::{
    NoRoute, Route, RouteConfig, STOP_WITHIN_M, distance_to_polyline, polyline_length, quantize,
};
use super::{Split, frames_at};
use crate::train::expert::ClearanceMap;

/// Minimum clearance of the ground-truth geodesic distance (m): the robot's half-width.
pub const GEODESIC_CLEARANCE_M: f64 = 0.45;

/// Episode parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeConfig {
    /// The world generator (its seed is replaced by each episode's world seed).
    pub world: LandmarkConfig,
    pub route: RouteConfig,
    pub expert: VlaExpertConfig,
    pub executor: Executor,
    /// Steps before the episode ends without a stop. Default 60.
    pub max_steps: usize,
    /// Camera frames are `image_size` × `image_size` px. Default 64.
    pub image_size: u32,
    /// A step is on the route when the robot is this close to the expert's route (m). Default 1.0.
    pub on_route_m: f64,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            world: LandmarkConfig::default(),
            route: RouteConfig::default(),
            expert: VlaExpertConfig::default(),
            executor: Executor::default(),
            max_steps: 60,
            image_size: DEFAULT_IMAGE_SIZE,
            on_route_m: 1.0,
        }
    }
}

impl EpisodeConfig {
    /// Routes of 1 to `n` landmarks, the goal included.
    pub fn with_route_landmarks(mut self, n: usize) -> Self {
        self.route.max_landmarks = n;
        self.route.min_landmarks = self.route.min_landmarks.min(n);
        self
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.world.validate()?;
        self.route.validate()?;
        self.expert.validate()?;
        self.executor.validate()?;
        let c = Check("EpisodeConfig");
        c.positive("max_steps", self.max_steps as f64)?;
        c.positive("image_size", f64::from(self.image_size))?;
        c.positive("on_route_m", self.on_route_m)
    }
}

/// A deviation injected into an episode, as the study's "lost" phases.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Deviation {
    /// From step `at_step`: `turn_steps` turns of 45° to the side with more room ahead after
    /// them (a ray cast), then `forward_steps` moves of 75 cm, whatever the driver answers.
    WrongTurn {
        at_step: usize,
        turn_steps: usize,
        forward_steps: usize,
    },
    /// Before step `at_step` is observed, the pose is moved `left_m` square to the route (to the
    /// route's left at the nearest route point; negative: right) and turned by `yaw_deg`. Of the
    /// displacements ±1, ±0.75, ±0.5 × `left_m` whose footprint is free, the first that ends at
    /// least 0.6 × |`left_m`| from the route is taken, else the one farthest from it.
    Push {
        at_step: usize,
        left_m: f64,
        yaw_deg: f64,
    },
}

impl Deviation {
    /// A wrong turn of 2 × 45° then 3 × 75 cm at `at_step`.
    pub fn wrong_turn(at_step: usize) -> Self {
        Deviation::WrongTurn {
            at_step,
            turn_steps: 2,
            forward_steps: 3,
        }
    }

    /// A push 2 m sideways with a 60° turn at `at_step`, to a side drawn by `rng`.
    pub fn push(at_step: usize, rng: &mut impl Rng) -> Self {
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        Deviation::Push {
            at_step,
            left_m: 2.0 * sign,
            yaw_deg: 60.0 * sign,
        }
    }

    /// The step it starts at.
    pub fn at_step(&self) -> usize {
        match *self {
            Deviation::WrongTurn { at_step, .. } | Deviation::Push { at_step, .. } => at_step,
        }
    }
}

/// Who chose the executed action of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    Expert,
    /// A random motion in place of the expert's (DART).
    Noise,
    Learner,
    /// A forced wrong turn.
    Injected,
}

/// One step of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Pose `[x, y, yaw]` when the step's frame is taken (m, rad).
    pub pose: [f64; 3],
    /// The label: the expert's answer from this pose, NaVILA's sentence.
    pub answer: String,
    /// The answer sentence of the action executed.
    pub executed: String,
    pub source: Source,
    /// The executed move was cut short (forward) or not made (turn) by an obstacle.
    pub collided: bool,
    /// A deviation acted on this step (a forced action, or the push just before its frame).
    pub injected: bool,
    /// Approach points already reached.
    pub stage: usize,
    /// A* path length from the pose to the goal's approach point (m); `None` when A* finds none.
    pub geodesic_m: Option<f64>,
    /// Distance from the pose to the expert's route (m).
    pub route_distance_m: f64,
    /// `route_distance_m ≤ on_route_m`.
    pub on_route: bool,
    /// Distance from the pose to the goal landmark's surface (m).
    pub goal_distance_m: f64,
}

/// One episode, a manifest line: everything needed to render its frames again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub split: Split,
    /// Index within the split.
    pub index: u64,
    pub world_seed: u64,
    /// The world generator, `seed` = `world_seed`.
    pub world: LandmarkConfig,
    pub image_size: u32,
    pub instruction: String,
    pub route: Route,
    pub steps: Vec<StepRecord>,
    /// Pose after the last executed action.
    pub final_pose: [f64; 3],
    /// The episode ended with a stop (not at `max_steps`).
    pub stopped: bool,
    /// Stopped within [`STOP_WITHIN_M`] of the goal landmark's surface (robot centre to
    /// footprint).
    pub success: bool,
    /// Final distance from the robot centre to the goal landmark's surface (m).
    pub final_distance_m: f64,
    /// Length driven (m).
    pub driven_m: f64,
    /// Probability of a random motion in place of the expert's.
    pub noise: f64,
    /// DAgger's β (probability that the expert drives a step), when a learner drove.
    pub beta: Option<f64>,
    pub deviation: Option<Deviation>,
}

/// What generation chose for one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub split: Split,
    pub index: u64,
}

impl EpisodeSpec {
    pub fn new(split: Split, index: u64) -> Self {
        Self { split, index }
    }

    /// The world seed: the split's range start plus the index.
    pub fn world_seed(&self) -> u64 {
        self.split.world_seed(self.index)
    }

    /// The seed of the route and of every random choice while driving (ChaCha8, distinct from
    /// the world's stream).
    pub fn episode_seed(&self) -> u64 {
        self.world_seed() ^ 0x005E_ED0F_E915_0DE5
    }
}

/// The learner of DAgger iterations: frames (NaVILA's 8, oldest first, black where the history is
/// short) and the instruction in, an answer sentence out. It is asked on every step it drives and
/// on every step of a forced wrong turn (its answer then overridden).
pub trait Learner {
    fn answer(
        &mut self,
        frames: &[RgbImage],
        instruction: &str,
    ) -> Result<String, Box<dyn std::error::Error + Send + Sync>>;
}

/// Who drives an episode.
pub enum Policy<'l> {
    /// The expert; with probability `noise` a step executes a uniformly drawn motion instead
    /// (never a stop), the label staying the expert's (DART).
    Expert { noise: f64 },
    /// With probability `beta` the expert's action, otherwise the learner's answer as NaVILA's
    /// evaluation parses it; the label is always the expert's (DAgger).
    Learner {
        learner: &'l mut dyn Learner,
        beta: f64,
    },
    /// The expert drives; the learner answers every step from the frames it sees and is not
    /// obeyed, so its attention can be read on the expert's own trajectory.
    Watched { learner: &'l mut dyn Learner },
}

/// Why an episode could not run.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    NoRoute(#[from] NoRoute),
    #[error("the route's goal {0:?} is not in the world")]
    MissingGoal(String),
    #[error("the learner failed at step {step}: {source}")]
    Learner {
        step: usize,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

fn pose3(p: &Pose2) -> [f64; 3] {
    [
        quantize(p.translation.x),
        quantize(p.translation.y),
        quantize(p.rotation.angle()),
    ]
}

/// The pose as the manifest stores it (each coordinate to 1e-9): episodes run on such poses,
/// so a replay from the manifest retraces them exactly.
pub fn canonical(p: &Pose2) -> Pose2 {
    pose2(pose3(p))
}

/// Pose from `[x, y, yaw]`.
pub fn pose2(p: [f64; 3]) -> Pose2 {
    Pose2::new(Vector2::new(p[0], p[1]), p[2])
}

/// What an episode's seeds make before anyone drives: the landmark world, the expert's clearance
/// map of it and the route with its instruction (`run_episode`'s start, and the demo's).
pub struct EpisodeSetup {
    pub world_cfg: LandmarkConfig,
    pub world: LandmarkWorld,
    pub map: ClearanceMap,
    pub route: Route,
}

impl EpisodeSetup {
    pub fn new(cfg: &EpisodeConfig, spec: EpisodeSpec) -> Result<Self, EpisodeError> {
        let world_cfg = LandmarkConfig {
            seed: spec.world_seed(),
            ..cfg.world.clone()
        };
        let world = LandmarkWorld::generate(world_cfg.clone())?;
        let map = clearance_map(world.terrain(), &cfg.expert)?;
        let route = Route::generate(&world, &map, &cfg.route, spec.episode_seed())?;
        Ok(Self {
            world_cfg,
            world,
            map,
            route,
        })
    }

    /// The landmark the route ends at.
    pub fn goal(&self) -> Result<&Landmark, EpisodeError> {
        find_goal(&self.world, &self.route)
    }
}

fn find_goal<'w>(world: &'w LandmarkWorld, route: &Route) -> Result<&'w Landmark, EpisodeError> {
    world
        .find(route.goal())
        .ok_or_else(|| EpisodeError::MissingGoal(route.goal().into()))
}

/// Runs one episode.
pub fn run_episode(
    cfg: &EpisodeConfig,
    spec: EpisodeSpec,
    policy: &mut Policy<'_>,
    deviation: Option<Deviation>,
) -> Result<EpisodeRecord, EpisodeError> {
    cfg.validate()?;
    let world_seed = spec.world_seed();
    let EpisodeSetup {
        world_cfg,
        world,
        map,
        route,
    } = EpisodeSetup::new(cfg, spec)?;
    let terrain = world.terrain();
    // Ground truth for the study: A* for the footprint's half-width alone, so that a pose the
    // expert would not plan through (pushed against a wall) still has a distance to go.
    let geodesic = ClearanceMap::new(
        terrain,
        crate::train::expert::ExpertConfig {
            min_clearance_m: GEODESIC_CLEARANCE_M,
            ..cfg.expert.planner.clone()
        },
    )?;
    let goal = find_goal(&world, &route)?;
    let expert = VlaExpert::new(&cfg.expert, terrain, &map, &cfg.executor, &route, goal);
    let goal_point = *expert.waypoints().last().expect("a route has a goal");
    let camera = match policy {
        Policy::Learner { .. } | Policy::Watched { .. } => {
            Some(Camera::new(LandmarkWorld::camera_config(cfg.image_size))?)
        }
        Policy::Expert { .. } => None,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(spec.episode_seed().wrapping_add(1));
    let mut pose = pose2(route.start);
    let mut stage = 0;
    let mut steps = Vec::new();
    let mut poses: Vec<Pose2> = Vec::new();
    let (mut stopped, mut driven) = (false, 0.0);
    let mut forced: Vec<Move> = Vec::new();
    for t in 0..cfg.max_steps {
        let mut injected = false;
        if let Some(d) = deviation.filter(|d| d.at_step() == t) {
            match d {
                Deviation::Push {
                    left_m, yaw_deg, ..
                } => {
                    pose = canonical(&pushed_pose(
                        &cfg.executor,
                        terrain,
                        &route.path,
                        &pose,
                        left_m,
                        yaw_deg,
                    ));
                    injected = true;
                }
                Deviation::WrongTurn {
                    turn_steps,
                    forward_steps,
                    ..
                } => {
                    forced = wrong_turn_moves(terrain, &pose, turn_steps, forward_steps);
                }
            }
        }
        expert.advance(&pose, &mut stage);
        let (label, _) = expert.act(&pose, stage);
        poses.push(pose);
        let (executed, source) = if let Some(mv) = forced.pop() {
            injected = true;
            // A learner still sees the frame and answers, as a deployed model does while the
            // robot is steered away; the forced move overrides its answer.
            if let Policy::Learner { learner, .. } | Policy::Watched { learner } = policy {
                let camera = camera.as_ref().expect("made for a learner");
                let frames = frames_at(&world, camera, cfg.image_size, &poses, t);
                learner
                    .answer(&frames, &route.instruction)
                    .map_err(|source| EpisodeError::Learner { step: t, source })?;
            }
            (mv, Source::Injected)
        } else {
            match policy {
                Policy::Expert { noise } => {
                    if *noise > 0.0 && rng.random::<f64>() < *noise {
                        let k = rng.random_range(0..Move::MOTIONS.len());
                        (Move::MOTIONS[k], Source::Noise)
                    } else {
                        (label, Source::Expert)
                    }
                }
                Policy::Learner { learner, beta } => {
                    if rng.random::<f64>() < *beta {
                        (label, Source::Expert)
                    } else {
                        let camera = camera.as_ref().expect("made for a learner");
                        let frames = frames_at(&world, camera, cfg.image_size, &poses, t);
                        let text = learner
                            .answer(&frames, &route.instruction)
                            .map_err(|source| EpisodeError::Learner { step: t, source })?;
                        (Move::from_answer(&text), Source::Learner)
                    }
                }
                Policy::Watched { learner } => {
                    let camera = camera.as_ref().expect("made for a learner");
                    let frames = frames_at(&world, camera, cfg.image_size, &poses, t);
                    learner
                        .answer(&frames, &route.instruction)
                        .map_err(|source| EpisodeError::Learner { step: t, source })?;
                    (label, Source::Expert)
                }
            }
        };
        let p = pose.translation.vector;
        let geodesic_m = geodesic
            .plan(p, goal_point)
            .map(|path| quantize(polyline_length(&path)));
        let route_distance_m = quantize(distance_to_polyline(p, &route.path));
        let (next, collided) = cfg.executor.execute(terrain, &pose, executed);
        driven += (next.translation.vector - p).norm();
        steps.push(StepRecord {
            pose: pose3(&pose),
            answer: label.answer(),
            executed: executed.answer(),
            source,
            collided,
            injected,
            stage,
            geodesic_m,
            route_distance_m,
            on_route: route_distance_m <= cfg.on_route_m,
            goal_distance_m: quantize(goal.distance(p)),
        });
        pose = canonical(&next);
        if executed == Move::Stop {
            stopped = true;
            break;
        }
    }
    let final_distance_m = quantize(goal.distance(pose.translation.vector));
    let (noise, beta) = match policy {
        Policy::Expert { noise } => (*noise, None),
        Policy::Learner { beta, .. } => (0.0, Some(*beta)),
        // The expert drives every step.
        Policy::Watched { .. } => (0.0, Some(1.0)),
    };
    Ok(EpisodeRecord {
        split: spec.split,
        index: spec.index,
        world_seed,
        world: world_cfg,
        image_size: cfg.image_size,
        instruction: route.instruction.clone(),
        final_pose: pose3(&pose),
        stopped,
        success: stopped && final_distance_m <= STOP_WITHIN_M,
        final_distance_m,
        driven_m: quantize(driven),
        noise,
        beta,
        deviation,
        route,
        steps,
    })
}

/// The moves a [`Deviation::WrongTurn`] forces from `pose`, last first (a stack to pop): either
/// side is wrong (the expert goes straight on or turns the other way), so the one with more room
/// after the turn is taken and the wrong leg is driven.
pub fn wrong_turn_moves(
    terrain: &navheads_sim::Terrain,
    pose: &Pose2,
    turn_steps: usize,
    forward_steps: usize,
) -> Vec<Move> {
    let yaw = pose.rotation.angle() + turn_steps as f64 * 45f64.to_radians();
    let room = |sign: f64| {
        let a = pose.rotation.angle() + sign * (yaw - pose.rotation.angle());
        terrain
            .cast(
                pose.translation.vector,
                Vector2::new(a.cos(), a.sin()),
                20.0,
            )
            .map_or(20.0, |h| h.0)
    };
    let wrong = if room(1.0) >= room(-1.0) {
        Move::Left(45)
    } else {
        Move::Right(45)
    };
    let mut forced: Vec<Move> = std::iter::repeat_n(wrong, turn_steps)
        .chain(std::iter::repeat_n(Move::Forward(75), forward_steps))
        .collect();
    forced.reverse();
    forced
}

/// The pushed pose ([`Deviation::Push`]); unchanged when no displacement is free.
pub fn pushed_pose(
    executor: &Executor,
    terrain: &navheads_sim::Terrain,
    path: &[[f64; 2]],
    pose: &Pose2,
    left_m: f64,
    yaw_deg: f64,
) -> Pose2 {
    let p = pose.translation.vector;
    // The route's direction at its point nearest the robot.
    let tangent = path
        .windows(2)
        .map(|w| {
            (
                Vector2::new(w[0][0], w[0][1]),
                Vector2::new(w[1][0], w[1][1]),
            )
        })
        .filter(|(a, b)| (b - a).norm() > 1e-9)
        .min_by(|x, y| {
            let d = |(a, b): &(Vector2<f64>, Vector2<f64>)| {
                distance_to_polyline(p, &[[a.x, a.y], [b.x, b.y]])
            };
            d(x).total_cmp(&d(y))
        })
        .map_or_else(
            || Vector2::new(pose.rotation.angle().cos(), pose.rotation.angle().sin()),
            |(a, b)| (b - a).normalize(),
        );
    let left = Vector2::new(-tangent.y, tangent.x);
    let yaw = pose.rotation.angle();
    let free: Vec<(Pose2, f64)> = [1.0, -1.0, 0.75, -0.75, 0.5, -0.5]
        .into_iter()
        .map(|f: f64| {
            Pose2::new(
                p + left * (left_m * f),
                wrap_angle(yaw + f.signum() * yaw_deg.to_radians()),
            )
        })
        .filter(|q| !executor.collides(terrain, q))
        .map(|q| (q, distance_to_polyline(q.translation.vector, path)))
        .collect();
    free.iter()
        .find(|(_, d)| *d >= 0.6 * left_m.abs())
        .or_else(|| free.iter().max_by(|a, b| a.1.total_cmp(&b.1)))
        .map_or(*pose, |(q, _)| *q)
}

/// One DAgger iteration: every episode of `specs` driven by `learner` mixed with the expert at
/// `beta`, labelled by the expert, in order.
pub fn dagger_iteration(
    cfg: &EpisodeConfig,
    specs: &[EpisodeSpec],
    learner: &mut dyn Learner,
    beta: f64,
) -> Result<Vec<EpisodeRecord>, EpisodeError> {
    let mut out = Vec::with_capacity(specs.len());
    for &spec in specs {
        let mut policy = Policy::Learner {
            learner: &mut *learner,
            beta,
        };
        out.push(run_episode(cfg, spec, &mut policy, None)?);
    }
    Ok(out)
}
