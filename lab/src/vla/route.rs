//! Routes and their instructions: from a start pose, 1–3 landmarks to visit, the last one the
//! goal; the A* path through an approach point beside each; then the instruction read off that
//! path ("go past the red pillar, then turn left at the blue wall, stop at the green box"), so a
//! turn's side is the side the path turns and every landmark named is one the path goes by.

use std::f64::consts::TAU;

use nalgebra::Vector2;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::train::expert::ClearanceMap;
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::geometry::wrap_angle;
use navheads_sim::{Landmark, LandmarkWorld};

/// "Past" holds when the route comes this close to the landmark's surface (m).
pub const PAST_WITHIN_M: f64 = 1.5;
/// "Stop at" holds when the route ends this close to the goal's surface (m); success uses the
/// same distance.
pub const STOP_WITHIN_M: f64 = 1.0;
/// Arc length on each side of a turn over which its heading change is measured (m).
pub const TURN_CHORD_M: f64 = 1.5;
/// Smallest heading change that the instruction calls a turn (degrees).
pub const TURN_MIN_DEG: f64 = 40.0;

/// Route generation parameters (this project's choices).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RouteConfig {
    /// Fewest landmarks on a route, the goal included. Default 1.
    pub min_landmarks: usize,
    /// Most landmarks on a route, the goal included. Default 3.
    pub max_landmarks: usize,
    /// Distance of a passed landmark's approach point from its surface (m). Default 0.9.
    pub via_offset_m: f64,
    /// Distance of the goal's approach point from its surface (m). Default 0.85.
    pub goal_offset_m: f64,
    /// Longest A* path accepted (m), so that an expert episode fits in 60 steps. Default 18.
    pub max_path_m: f64,
    /// The start keeps at least this far from the goal's surface (m). Default 3.
    pub min_start_goal_m: f64,
    /// The start's clearance from every obstacle (m). Default 1.0.
    pub start_clearance_m: f64,
    /// Routes drawn before giving up on a world. Default 200.
    pub max_tries: usize,
}

impl Default for RouteConfig {
    fn default() -> Self {
        Self {
            min_landmarks: 1,
            max_landmarks: 3,
            via_offset_m: 0.9,
            goal_offset_m: 0.85,
            max_path_m: 18.0,
            min_start_goal_m: 3.0,
            start_clearance_m: 1.0,
            max_tries: 200,
        }
    }
}

impl RouteConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("RouteConfig");
        c.positive("min_landmarks", self.min_landmarks as f64)?;
        c.less(
            "min_landmarks",
            self.min_landmarks as f64,
            "max_landmarks + 1",
            self.max_landmarks as f64 + 1.0,
        )?;
        c.positive("via_offset_m", self.via_offset_m)?;
        c.less("via_offset_m", self.via_offset_m, "1.5", PAST_WITHIN_M)?;
        c.positive("goal_offset_m", self.goal_offset_m)?;
        c.less("goal_offset_m", self.goal_offset_m, "1.0", STOP_WITHIN_M)?;
        c.positive("max_path_m", self.max_path_m)?;
        c.non_negative("min_start_goal_m", self.min_start_goal_m)?;
        c.non_negative("start_clearance_m", self.start_clearance_m)?;
        c.positive("max_tries", self.max_tries as f64)
    }
}

/// Which way a turn goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// "left" / "right".
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

/// What a clause asks of the route at its landmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "side")]
pub enum ClauseKind {
    /// Go by within [`PAST_WITHIN_M`].
    Past,
    /// Go by within [`PAST_WITHIN_M`] and turn by at least [`TURN_MIN_DEG`] to that side there.
    Turn(Side),
    /// End within [`STOP_WITHIN_M`], facing it.
    Stop,
}

/// One clause of an instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clause {
    #[serde(flatten)]
    pub kind: ClauseKind,
    /// The landmark's name ("red pillar").
    pub landmark: String,
    /// The approach point beside it that the route goes through (world, m).
    pub point: [f64; 2],
    /// The clause as written in the instruction.
    pub text: String,
}

/// A route: where it starts, what the instruction says, and the expert's A* path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Route {
    /// Start pose `[x, y, yaw]` (m, rad).
    pub start: [f64; 3],
    pub clauses: Vec<Clause>,
    /// The clauses joined into one sentence.
    pub instruction: String,
    /// The A* path from the start through every approach point, thinned to points at least
    /// 0.25 m apart (the approach points kept).
    pub path: Vec<[f64; 2]>,
    /// Length of the unthinned A* path (m).
    pub path_length_m: f64,
}

/// A world gave no acceptable route in `max_tries` draws.
#[derive(Debug, Clone, thiserror::Error)]
#[error("no route found in world {seed} after {tries} draws")]
pub struct NoRoute {
    pub seed: u64,
    pub tries: usize,
}

fn v(p: [f64; 2]) -> Vector2<f64> {
    Vector2::new(p[0], p[1])
}

fn a(p: Vector2<f64>) -> [f64; 2] {
    [quantize(p.x), quantize(p.y)]
}

/// `x` snapped to a multiple of 1e-9: the shortest decimal of such a value has at most 9 decimals, which
/// serde_json's default parser reads back exactly, so a manifest reproduces every pose bit for
/// bit.
pub fn quantize(x: f64) -> f64 {
    (x * 1e9).round() / 1e9
}

/// Total length of a polyline (m).
pub fn polyline_length(path: &[Vector2<f64>]) -> f64 {
    path.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// Distance from `p` to a polyline (m).
pub fn distance_to_polyline(p: Vector2<f64>, path: &[[f64; 2]]) -> f64 {
    if path.len() == 1 {
        return (v(path[0]) - p).norm();
    }
    path.windows(2)
        .map(|w| {
            let (a, b) = (v(w[0]), v(w[1]));
            let ab = b - a;
            let t = if ab.norm_squared() > 0.0 {
                ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (a + t * ab - p).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The point at arc length `s` along a polyline (clamped to its ends).
pub(crate) fn point_at(path: &[Vector2<f64>], s: f64) -> Vector2<f64> {
    let mut left = s.max(0.0);
    for w in path.windows(2) {
        let len = (w[1] - w[0]).norm();
        if left <= len && len > 0.0 {
            return w[0] + (w[1] - w[0]) * (left / len);
        }
        left -= len;
    }
    *path.last().expect("non-empty path")
}

/// Signed heading change (rad, left positive) of a polyline at arc length `s`: the chord from
/// `s − TURN_CHORD_M` to `s` against the chord from `s` to `s + TURN_CHORD_M`.
pub fn heading_change(path: &[Vector2<f64>], s: f64) -> f64 {
    let (p0, p1, p2) = (
        point_at(path, s - TURN_CHORD_M),
        point_at(path, s),
        point_at(path, s + TURN_CHORD_M),
    );
    let (d_in, d_out) = (p1 - p0, p2 - p1);
    wrap_angle(d_out.y.atan2(d_out.x) - d_in.y.atan2(d_in.x))
}

/// Arc length of the polyline point nearest `p`.
fn arc_of_nearest(path: &[Vector2<f64>], p: Vector2<f64>) -> f64 {
    let mut s = 0.0;
    let (mut best, mut best_s) = (f64::INFINITY, 0.0);
    for w in path.windows(2) {
        let ab = w[1] - w[0];
        let len = ab.norm();
        let t = if len > 0.0 {
            ((p - w[0]).dot(&ab) / (len * len)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let d = (w[0] + t * ab - p).norm();
        if d < best {
            (best, best_s) = (d, s + t * len);
        }
        s += len;
    }
    best_s
}

/// A point `offset` m from the landmark's surface along `dir` from its centre, if its nearest
/// surface point is within 0.1 m of that offset (not tucked into a corner).
fn approach_point(l: &Landmark, dir: Vector2<f64>, offset: f64) -> Option<Vector2<f64>> {
    let c = l.center();
    let (_, t_out) = l.footprint.ray_interval(c, dir)?;
    let p = c + dir * (t_out + offset);
    (l.distance(p) >= offset - 0.1).then_some(p)
}

const TEMPLATES_PAST: [&str; 3] = ["go past the {l}", "walk past the {l}", "pass the {l}"];
const TEMPLATES_TURN: [&str; 3] = [
    "turn {s} at the {l}",
    "at the {l}, turn {s}",
    "go to the {l} and turn {s}",
];
const TEMPLATES_STOP: [&str; 3] = [
    "stop at the {l}",
    "go to the {l} and stop",
    "walk to the {l} and stop there",
];
const JOINERS: [&str; 2] = [", ", ", then "];

/// Every clause an instruction can hold, for every landmark and side, as an instruction's first
/// clause (capitalised) and after each joiner: the words a tokenizer for these instructions needs.
pub fn clause_corpus() -> Vec<String> {
    let mut out = Vec::new();
    for colour in navheads_sim::landmarks::Colour::ALL {
        for shape in navheads_sim::landmarks::Shape::ALL {
            let l = format!("{} {}", colour.name(), shape.name());
            let filled = TEMPLATES_PAST
                .iter()
                .chain(&TEMPLATES_STOP)
                .map(|t| t.replace("{l}", &l))
                .chain(TEMPLATES_TURN.iter().flat_map(|t| {
                    [Side::Left, Side::Right].map(|s| t.replace("{l}", &l).replace("{s}", s.name()))
                }));
            for clause in filled {
                out.push(sentence(&clause));
                out.extend(JOINERS.iter().map(|j| format!("{j}{clause}.")));
            }
        }
    }
    out
}

/// Joined clauses as an instruction reads: the first letter capitalised, a full stop at the end
/// (an empty text stays empty).
fn sentence(text: &str) -> String {
    let mut chars = text.chars();
    match chars.next() {
        Some(f) => format!("{}{}.", f.to_uppercase(), chars.as_str()),
        None => String::new(),
    }
}

fn clause_text(kind: ClauseKind, landmark: &str, rng: &mut ChaCha8Rng) -> String {
    let (templates, side) = match kind {
        ClauseKind::Past => (&TEMPLATES_PAST, ""),
        ClauseKind::Turn(s) => (&TEMPLATES_TURN, s.name()),
        ClauseKind::Stop => (&TEMPLATES_STOP, ""),
    };
    templates[rng.random_range(0..templates.len())]
        .replace("{l}", landmark)
        .replace("{s}", side)
}

impl Route {
    /// Draws a route in `world` with the planner `map` (built on `world.terrain()`), from the
    /// ChaCha8 stream `seed`.
    pub fn generate(
        world: &LandmarkWorld,
        map: &ClearanceMap,
        cfg: &RouteConfig,
        seed: u64,
    ) -> Result<Self, NoRoute> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..cfg.max_tries)
            .find_map(|_| Self::draw(world, map, cfg, &mut rng))
            .ok_or(NoRoute {
                seed: world.config().seed,
                tries: cfg.max_tries,
            })
    }

    fn draw(
        world: &LandmarkWorld,
        map: &ClearanceMap,
        cfg: &RouteConfig,
        rng: &mut ChaCha8Rng,
    ) -> Option<Self> {
        let size = world.config().size_m;
        let terrain = world.terrain();
        let start = Vector2::new(
            quantize(1.0 + rng.random::<f64>() * (size - 2.0)),
            quantize(1.0 + rng.random::<f64>() * (size - 2.0)),
        );
        let yaw = quantize(wrap_angle(rng.random::<f64>() * TAU));
        if terrain.clearance(start, cfg.start_clearance_m) < cfg.start_clearance_m {
            return None;
        }
        let n = rng.random_range(cfg.min_landmarks..=cfg.max_landmarks);
        let mut order: Vec<usize> = (0..world.landmarks().len()).collect();
        order.shuffle(rng);
        let chosen: Vec<&Landmark> = order
            .iter()
            .take(n)
            .map(|&k| &world.landmarks()[k])
            .collect();
        let goal = *chosen.last()?;
        if goal.distance(start) < cfg.min_start_goal_m {
            return None;
        }
        let min_clear = map.config().min_clearance_m;
        let mut path = vec![start];
        let mut points = Vec::new();
        for (i, l) in chosen.iter().enumerate() {
            let last = i + 1 == chosen.len();
            let offset = if last {
                cfg.goal_offset_m
            } else {
                cfg.via_offset_m
            };
            let prev = *path.last()?;
            let next = chosen.get(i + 1).map(|m| m.center());
            let mut candidates: Vec<(f64, Vector2<f64>)> = (0..24)
                .filter_map(|k| {
                    let ang = k as f64 * TAU / 24.0;
                    approach_point(l, Vector2::new(ang.cos(), ang.sin()), offset)
                })
                .filter(|&p| map.at(p) >= min_clear.min(offset - 0.1))
                .map(|p| {
                    let score = (p - prev).norm() + next.map_or(0.0, |q| (q - p).norm());
                    (score, p)
                })
                .collect();
            candidates.sort_by(|x, y| x.0.total_cmp(&y.0));
            let (point, segment) = candidates.iter().take(3).find_map(|&(_, p)| {
                let p = v(a(p));
                map.plan(prev, p).map(|seg| (p, seg))
            })?;
            path.extend_from_slice(&segment[1..]);
            points.push(point);
        }
        let length = polyline_length(&path);
        if length > cfg.max_path_m {
            return None;
        }
        // Read each clause off the path.
        let mut clauses = Vec::new();
        for (l, &p) in chosen.iter().zip(&points) {
            let kind = if std::ptr::eq(*l, goal) {
                ClauseKind::Stop
            } else {
                let turn = heading_change(&path, arc_of_nearest(&path, p)).to_degrees();
                if turn >= TURN_MIN_DEG {
                    ClauseKind::Turn(Side::Left)
                } else if turn <= -TURN_MIN_DEG {
                    ClauseKind::Turn(Side::Right)
                } else {
                    ClauseKind::Past
                }
            };
            let name = l.name();
            clauses.push(Clause {
                kind,
                text: clause_text(kind, &name, rng),
                landmark: name,
                point: a(p),
            });
        }
        let mut instruction = String::new();
        for (i, c) in clauses.iter().enumerate() {
            if i > 0 {
                instruction.push_str(JOINERS[rng.random_range(0..JOINERS.len())]);
            }
            instruction.push_str(&c.text);
        }
        let instruction = sentence(&instruction);
        Some(Self {
            start: [start.x, start.y, yaw],
            instruction,
            path: thin(&path, &points, 0.25),
            path_length_m: quantize(length),
            clauses,
        })
    }

    /// The approach points, in order (the last one beside the goal).
    pub fn waypoints(&self) -> Vec<Vector2<f64>> {
        self.clauses.iter().map(|c| v(c.point)).collect()
    }

    /// The goal landmark's name.
    pub fn goal(&self) -> &str {
        self.clauses.last().map_or("", |c| c.landmark.as_str())
    }

    /// Checks that every clause is true of the route's path in `world`: each landmark exists and
    /// is named in the text, the path goes by each passed or turned-at landmark within
    /// [`PAST_WITHIN_M`] and turns to the named side by at least [`TURN_MIN_DEG`] there, and
    /// ends within [`STOP_WITHIN_M`] of the goal. The error says which clause fails.
    pub fn check(&self, world: &LandmarkWorld) -> Result<(), String> {
        let path: Vec<Vector2<f64>> = self.path.iter().map(|&p| v(p)).collect();
        if self.clauses.is_empty() || path.is_empty() {
            return Err("an empty route".into());
        }
        for (i, c) in self.clauses.iter().enumerate() {
            let l = world
                .find(&c.landmark)
                .ok_or_else(|| format!("clause {i}: no {} in the world", c.landmark))?;
            if !c.text.contains(&c.landmark) || !self.instruction.to_lowercase().contains(&c.text) {
                return Err(format!("clause {i}: {:?} is not in the text", c.landmark));
            }
            let nearest = self
                .path
                .iter()
                .map(|&p| l.distance(v(p)))
                .fold(f64::INFINITY, f64::min);
            let last = i + 1 == self.clauses.len();
            match c.kind {
                ClauseKind::Stop if !last => {
                    return Err(format!("clause {i}: stop before the end"));
                }
                ClauseKind::Stop => {
                    let end = l.distance(*path.last().expect("non-empty"));
                    if end > STOP_WITHIN_M {
                        return Err(format!("the route ends {end:.2} m from the {}", c.landmark));
                    }
                }
                _ if last => return Err(format!("clause {i}: the last clause is not a stop")),
                ClauseKind::Past | ClauseKind::Turn(_) if nearest > PAST_WITHIN_M => {
                    return Err(format!(
                        "clause {i}: the route passes {nearest:.2} m from the {}",
                        c.landmark
                    ));
                }
                ClauseKind::Past => {}
                ClauseKind::Turn(side) => {
                    if !c.text.contains(side.name()) {
                        return Err(format!("clause {i}: {:?} does not say {side:?}", c.text));
                    }
                    let turn = heading_change(&path, arc_of_nearest(&path, v(c.point)));
                    let signed = match side {
                        Side::Left => turn,
                        Side::Right => -turn,
                    };
                    if signed.to_degrees() < TURN_MIN_DEG - 10.0 {
                        return Err(format!(
                            "clause {i}: the route turns {:.0}° (left positive) at the {}",
                            turn.to_degrees(),
                            c.landmark
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// Keeps the points of `path` at least `spacing` apart, every `keep` point and both ends.
fn thin(path: &[Vector2<f64>], keep: &[Vector2<f64>], spacing: f64) -> Vec<[f64; 2]> {
    let mut out: Vec<Vector2<f64>> = Vec::new();
    for (i, &p) in path.iter().enumerate() {
        let must = i == 0 || i + 1 == path.len() || keep.iter().any(|k| (k - p).norm() < 1e-9);
        if must || out.last().is_none_or(|q| (q - p).norm() >= spacing) {
            out.push(p);
        }
    }
    out.into_iter().map(a).collect()
}
