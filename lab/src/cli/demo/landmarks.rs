//! `demo --vla-episode SPLIT:INDEX`: one episode of the trained VLA's own simulator through the
//! server. The landmark world, start and instruction of that episode; NaVILA's answers carried out
//! exactly, as in its training data (`vla::Executor`); optionally a deviation injected (the
//! study's push or forced wrong turn); the server's detector (the sweep's `best_config.json`)
//! watching the model's own heads. When it fires, the demo asks the server to roll back, and the
//! robot returns to the checkpoint pose along the poses it passed, and the episode goes on from
//! there.

use std::path::Path;

use anyhow::{Context, bail};
use image::RgbImage;
use navheads_api::{DetectorConfig, FinishRequest, Pose, StepRequest, TraceEvent};
use navheads_controller::PlannerClient;
use navheads_controller::RollbackPhase;
use navheads_controller::client::{episode_request, planar_pose};
use navheads_controller::geometry::Pose2;
use navheads_heads::config::DetectorConfigFile;
use navheads_lab::vla::eval::{DeviationChoice, deviation_for, spl};
use navheads_lab::vla::expert::clearance_map;
use navheads_lab::vla::route::STOP_WITHIN_M;
use navheads_lab::vla::{
    Deviation, EpisodeConfig, EpisodeSpec, Move, Policy, Route, Split, VlaExpert, pushed_pose,
    render, run_episode, wrong_turn_moves,
};
use navheads_sim::{Camera, LandmarkConfig, LandmarkWorld};
use serde_json::json;

use super::figures::{draw_map, draw_r_t, font};
use super::follow::{Attempt, Tick};

/// Which episode: `test:17` is the 18th episode of the test split (world seed 2,000,017).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VlaEpisode {
    pub split: Split,
    pub index: u64,
}

pub fn parse_vla_episode(text: &str) -> Result<VlaEpisode, String> {
    let (split, index) = text
        .split_once(':')
        .ok_or_else(|| format!("`{text}`: SPLIT:INDEX, e.g. test:17"))?;
    let split = match split {
        "train" => Split::Train,
        "val" => Split::Val,
        "test" => Split::Test,
        other => return Err(format!("`{other}`: the split is train, val or test")),
    };
    let index: u64 = index
        .parse()
        .map_err(|_| format!("`{index}`: the index is a whole number"))?;
    if index >= navheads_lab::vla::SPLIT_SEEDS {
        return Err(format!(
            "{index}: a split has {} episodes",
            navheads_lab::vla::SPLIT_SEEDS
        ));
    }
    Ok(VlaEpisode { split, index })
}

/// What the landmark mode needs besides the server.
pub struct LandmarkRun<'a> {
    pub episode: VlaEpisode,
    pub deviation: DeviationChoice,
    pub deviation_step: Option<usize>,
    pub detector: Option<&'a Path>,
    /// The A* expert drives and the model's answers are not obeyed: the detector then reads the
    /// model's attention on the expert's trajectory (the study's `watch` logs).
    pub expert_drives: bool,
    pub max_steps: usize,
    pub max_rollbacks: u64,
    pub out: &'a Path,
}

/// How the episode went, for the closing lines and the tests (`trace.json` holds the rest).
#[derive(Debug, serde::Serialize)]
pub struct LandmarkOutcome {
    pub episode_id: String,
    pub world_seed: u64,
    pub instruction: String,
    pub deviation: Option<Deviation>,
    /// Server step indices at which the detector fired.
    pub fired_at: Vec<u64>,
    pub rollbacks: u64,
    pub stopped: bool,
    pub success: bool,
    pub spl: f64,
    pub final_distance_m: f64,
    pub path_m: f64,
    pub answers: usize,
}

pub fn run(
    client: &PlannerClient,
    url: &str,
    run: &LandmarkRun,
) -> anyhow::Result<LandmarkOutcome> {
    let spec = EpisodeSpec::new(run.episode.split, run.episode.index);
    let cfg = EpisodeConfig::default();
    let world = LandmarkWorld::generate(LandmarkConfig {
        seed: spec.world_seed(),
        ..cfg.world.clone()
    })?;
    let terrain = world.terrain();
    let map = clearance_map(terrain, &cfg.expert)?;
    let route = Route::generate(&world, &map, &cfg.route, spec.episode_seed())?;
    let goal = world
        .find(route.goal())
        .with_context(|| format!("the route's goal {} is not in the world", route.goal()))?;
    let camera = Camera::new(LandmarkWorld::camera_config(cfg.image_size))?;
    let driver = VlaExpert::new(&cfg.expert, terrain, &map, &cfg.executor, &route, goal);
    // The clean expert's length, for SPL.
    let expert = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, None)?;
    let deviation = deviation_for(run.deviation, run.deviation_step, spec);

    let detector = run
        .detector
        .map(|p| {
            DetectorConfig::from_json_file(p).with_context(|| format!("--detector {}", p.display()))
        })
        .transpose()?;
    let created = client
        .create_episode(&episode_request(route.instruction.clone(), detector))
        .with_context(|| format!("creating the episode on {url}"))?;
    let id = created.episode_id.clone();
    let spec_d = &created.detector;
    println!(
        "server {url}: episode {id}{}\nworld seed {} ({:?} episode {}), instruction: {}\ndetector: heads {:?}, W = {}, P = {}, τ = {} ({:?}){}",
        if run.expert_drives {
            " (the expert drives; the model's answers are not obeyed)"
        } else {
            ""
        },
        spec.world_seed(),
        run.episode.split,
        run.episode.index,
        route.instruction,
        spec_d.heads,
        spec_d.window,
        spec_d.patience,
        spec_d.threshold,
        spec_d.direction,
        match deviation {
            Some(d) => format!("\ndeviation: {d:?}"),
            None => String::new(),
        }
    );
    println!(
        "\n{:>4}  {:<24}  {:<28} {:>8} {:>7}  {:<8} {:>5}",
        "step", "pose (x m, y m, yaw)", "action", "R_t", "E_t", "state", "k/P"
    );

    let mut pose = navheads_lab::vla::episode::pose2(route.start);
    // The pose each server step was posted from (rolled-back steps are overwritten).
    let mut posted: Vec<Pose2> = Vec::new();
    let mut ticks = vec![Tick {
        pose,
        phase: RollbackPhase::Navigating,
    }];
    let mut attempts = Vec::new();
    let mut forced: Vec<Move> = Vec::new();
    let mut deviated = false;
    let (mut fired_at, mut rollbacks, mut stopped, mut answers) = (Vec::new(), 0u64, false, 0);
    let mut path_m = 0.0;
    let mut step = 0usize;
    // The expert's progress along the route at each server step, restored on a rollback.
    let mut stages: Vec<usize> = Vec::new();
    let mut stage = 0usize;
    let mut repeated = false;
    while answers < run.max_steps {
        if let Some(d) = deviation.filter(|d| !deviated && d.at_step() == step) {
            deviated = true;
            match d {
                Deviation::Push {
                    left_m, yaw_deg, ..
                } => {
                    pose = pushed_pose(&cfg.executor, terrain, &route.path, &pose, left_m, yaw_deg);
                    ticks.push(Tick {
                        pose,
                        phase: RollbackPhase::Navigating,
                    });
                    println!(
                        "      pushed to ({:.2}, {:.2})",
                        pose.translation.x, pose.translation.y
                    );
                }
                Deviation::WrongTurn {
                    turn_steps,
                    forward_steps,
                    ..
                } => forced = wrong_turn_moves(terrain, &pose, turn_steps, forward_steps),
            }
        }
        let frame = render(&world, &camera, &pose);
        let resp = client
            .step(&id, &step_request(&frame, &pose)?)
            .with_context(|| format!("step {step} of episode {id}"))?;
        answers += 1;
        if posted.len() <= resp.step as usize {
            posted.resize(resp.step as usize + 1, pose);
        }
        posted[resp.step as usize] = pose;
        driver.advance(&pose, &mut stage);
        if stages.len() <= resp.step as usize {
            stages.resize(resp.step as usize + 1, stage);
        }
        stages[resp.step as usize] = stage;
        let action = resp
            .action
            .as_ref()
            .context("the server answered the step with no action")?;
        let mv = forced.pop();
        let executed = mv.unwrap_or_else(|| {
            if run.expert_drives {
                driver.act(&pose, stage).0
            } else {
                Move::from_action(action)
            }
        });
        let anomaly = resp.anomaly.as_ref();
        let said = if run.expert_drives {
            format!(" (model: {})", describe(Move::from_action(action)))
        } else {
            String::new()
        };
        println!(
            "{:>4}  ({:6.2}, {:6.2}, {:5.0}°)  {:<28} {:>8} {:>7}  {:<8} {:>5}{said}",
            resp.step,
            pose.translation.x,
            pose.translation.y,
            pose.rotation.angle().to_degrees(),
            format!(
                "{}{}",
                describe(executed),
                if mv.is_some() { " (forced)" } else { "" }
            ),
            anomaly
                .and_then(|a| a.r_t)
                .map_or("-".into(), |r| format!("{r:.3}")),
            anomaly.map_or("-".into(), |a| format!("{:.4}", a.e_t)),
            anomaly.map_or("-".into(), |a| format!("{:?}", a.state).to_lowercase()),
            anomaly.map_or("-".into(), |a| format!(
                "{}/{}",
                a.consecutive, spec_d.patience
            )),
        );
        if anomaly.is_some_and(|a| a.fired) {
            fired_at.push(resp.step);
            if rollbacks >= run.max_rollbacks {
                println!("      the detector fired again after {rollbacks} rollback(s): ending");
                repeated = true;
                break;
            }
            let rb = client
                .rollback(&id)
                .with_context(|| format!("rolling back episode {id}"))?;
            rollbacks += 1;
            let checkpoint = planar_pose(&rb.checkpoint.pose);
            attempts.push(Attempt {
                from_tick: ticks.len() - 1,
                started_s: answers as f64,
                checkpoint,
            });
            // Back along the poses posted since the checkpoint, as the runtime's retrace does.
            let back = rb.checkpoint.step as usize;
            for p in posted[back..].iter().rev() {
                ticks.push(Tick {
                    pose: *p,
                    phase: RollbackPhase::Recovering,
                });
            }
            pose = checkpoint;
            posted.truncate(back + 1);
            stage = stages.get(back).copied().unwrap_or(0);
            stages.truncate(back + 1);
            forced.clear();
            step = rb.next_step as usize;
            println!(
                "      ALARM at step {}: rolled back to the checkpoint of step {} at ({:.2}, {:.2}); next step {}{}",
                resp.step,
                rb.checkpoint.step,
                checkpoint.translation.x,
                checkpoint.translation.y,
                rb.next_step,
                rb.banned_answer
                    .as_deref()
                    .map_or(String::new(), |b| format!(", banned: {b}"))
            );
            continue;
        }
        if executed == Move::Stop {
            stopped = true;
            break;
        }
        let (next, _collided) = cfg.executor.execute(terrain, &pose, executed);
        path_m += (next.translation.vector - pose.translation.vector).norm();
        pose = next;
        ticks.push(Tick {
            pose,
            phase: RollbackPhase::Navigating,
        });
        step = resp.step as usize + 1;
    }
    let final_distance_m = goal.distance(pose.translation.vector);
    let success = stopped && final_distance_m <= STOP_WITHIN_M;
    let spl = spl(success, path_m, expert.driven_m);
    client
        .finish(
            &id,
            &FinishRequest {
                success,
                spl,
                extra: [
                    ("demo".to_string(), json!(true)),
                    ("world_seed".to_string(), json!(spec.world_seed())),
                    ("distance_to_goal".to_string(), json!(final_distance_m)),
                    ("path_length_m".to_string(), json!(path_m)),
                ]
                .into_iter()
                .collect(),
            },
        )
        .with_context(|| format!("finishing episode {id}"))?;
    let trace = client.episode(&id)?.trace;
    let outcome = LandmarkOutcome {
        episode_id: id,
        world_seed: spec.world_seed(),
        instruction: route.instruction.clone(),
        deviation,
        fired_at,
        rollbacks,
        stopped,
        success,
        spl,
        final_distance_m,
        path_m,
        answers,
    };
    println!(
        "\nended: {} after {} answers, {} rollback(s); {:.2} m driven, {:.2} m from the goal ({}){}",
        match (stopped, repeated) {
            (true, _) if run.expert_drives => "the expert said stop",
            (true, _) => "the model said stop",
            (false, true) => "the alarm came again after --max-rollbacks rollbacks",
            (false, false) => "--max-steps reached",
        },
        outcome.answers,
        outcome.rollbacks,
        path_m,
        final_distance_m,
        if success { "success" } else { "no success" },
        match (deviation, outcome.fired_at.first()) {
            (Some(d), Some(&f)) => format!(
                "; deviation at step {}, first alarm at step {f} (delay {})",
                d.at_step(),
                f as i64 - d.at_step() as i64
            ),
            (Some(d), None) => format!("; deviation at step {}, no alarm", d.at_step()),
            (None, Some(&f)) => format!("; no deviation, alarm at step {f}"),
            (None, None) => "; no deviation, no alarm".into(),
        }
    );
    write_outputs(
        run.out,
        terrain,
        &ticks,
        &attempts,
        &trace,
        spec_d.threshold,
        &outcome,
    )?;
    Ok(outcome)
}

fn describe(mv: Move) -> String {
    match mv {
        Move::Forward(cm) => format!("forward {cm} cm"),
        Move::Left(deg) => format!("turn left {deg}°"),
        Move::Right(deg) => format!("turn right {deg}°"),
        Move::Stop => "stop".into(),
    }
}

fn step_request(frame: &RgbImage, pose: &Pose2) -> anyhow::Result<StepRequest> {
    use base64::Engine;
    let mut png = std::io::Cursor::new(Vec::new());
    frame.write_to(&mut png, image::ImageFormat::Png)?;
    Ok(StepRequest {
        image: base64::engine::general_purpose::STANDARD.encode(png.into_inner()),
        pose: Pose {
            x: pose.translation.x,
            y: pose.translation.y,
            z: 0.0,
            yaw: pose.rotation.angle(),
        },
        infer: true,
        decoding: navheads_api::Decoding::Constrained,
        return_attention: false,
        seq: None,
    })
}

/// `trace.json`, `outcome.json`, `map.png` and `r_t.png` in --out.
fn write_outputs(
    out: &Path,
    terrain: &navheads_sim::Terrain,
    ticks: &[Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    tau: f64,
    outcome: &LandmarkOutcome,
) -> anyhow::Result<()> {
    let write = |name: &str, text: String| -> anyhow::Result<()> {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write("trace.json", serde_json::to_string_pretty(trace)?)?;
    write(
        "outcome.json",
        serde_json::to_string_pretty(outcome)? + "\n",
    )?;
    let text = font();
    if !text {
        eprintln!("note: no TrueType font found (set NAVHEADS_FONT); the PNGs have no text");
    }
    let map_path = out.join("map.png");
    draw_map(&map_path, terrain, ticks, attempts, trace, text)
        .with_context(|| format!("drawing {}", map_path.display()))?;
    let r_t_path = out.join("r_t.png");
    draw_r_t(&r_t_path, trace, tau, text)
        .with_context(|| format!("drawing {}", r_t_path.display()))?;
    println!(
        "wrote {}, {}, {}/trace.json, {}/outcome.json",
        map_path.display(),
        r_t_path.display(),
        out.display(),
        out.display()
    );
    if trace.is_empty() {
        bail!("the server's trace is empty");
    }
    Ok(())
}
