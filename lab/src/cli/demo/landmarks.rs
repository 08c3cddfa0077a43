//! `demo --vla-episode SPLIT:INDEX`: one episode of the trained VLA's own simulator through the
//! server. The landmark world, start and instruction of that episode; NaVILA's answers carried out
//! exactly, as in its training data (`vla::Executor`); optionally a deviation injected (the
//! study's push or forced wrong turn); the server's detector (the sweep's `best_config.json`)
//! watching the model's own heads. When it fires, the demo asks the server to roll back, and the
//! robot returns to the checkpoint pose along the poses it passed, and the episode goes on from
//! there.

use std::path::Path;

use anyhow::Context;
use nalgebra::{Isometry3, Vector3};
use navheads_api::{DetectorConfig, FinishRequest};
use navheads_controller::client::{episode_request, planar_pose, step_request};
use navheads_controller::geometry::Pose2;
use navheads_controller::{PlannerClient, RollbackPhase};
use navheads_heads::config::DetectorConfigFile;
use navheads_lab::vla::eval::{DeviationChoice, deviation_for, spl};
use navheads_lab::vla::route::STOP_WITHIN_M;
use navheads_lab::vla::{
    Deviation, EpisodeConfig, EpisodeSetup, EpisodeSpec, Move, Policy, Split, VlaExpert,
    pushed_pose, run_episode, wrong_turn_moves,
};
use navheads_sim::{Camera, LandmarkWorld};
use serde_json::json;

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
    let split = <Split as clap::ValueEnum>::from_str(split, false)
        .map_err(|_| format!("`{split}`: the split is train, val or test"))?;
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
    /// The worlds and routes.
    pub task: crate::cli::vla_task::TaskArgs,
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
    let cfg = run.task.apply(EpisodeConfig::default());
    let setup = EpisodeSetup::new(&cfg, spec)?;
    let (world, map, route) = (&setup.world, &setup.map, &setup.route);
    let terrain = world.terrain();
    let goal = setup.goal()?;
    let camera = Camera::new(LandmarkWorld::camera_config(cfg.image_size))?;
    let driver = VlaExpert::new(&cfg.expert, terrain, map, &cfg.executor, route, goal);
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
    // Per server step: the pose its frame was posted from and the expert's progress along the
    // route there (a rollback truncates both to the checkpoint's step).
    let mut posted: Vec<(Pose2, usize)> = Vec::new();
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
        let frame = camera.render(terrain, &pose);
        let odometry = Isometry3::new(
            Vector3::new(pose.translation.x, pose.translation.y, 0.0),
            Vector3::z() * pose.rotation.angle(),
        );
        let resp = client
            .step(&id, &step_request(&frame, &odometry)?)
            .with_context(|| format!("step {step} of episode {id}"))?;
        answers += 1;
        driver.advance(&pose, &mut stage);
        // The server numbers steps on from the last one it kept (after a rollback, the checkpoint).
        posted.truncate(resp.step as usize);
        posted.push((pose, stage));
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
            for &(p, _) in posted[back..].iter().rev() {
                ticks.push(Tick {
                    pose: p,
                    phase: RollbackPhase::Recovering,
                });
            }
            pose = checkpoint;
            posted.truncate(back + 1);
            stage = posted.last().map_or(0, |&(_, s)| s);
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
    super::write_figures(
        run.out,
        terrain,
        &ticks,
        &attempts,
        &trace,
        spec_d.threshold,
    )?;
    let path = run.out.join("outcome.json");
    std::fs::write(&path, serde_json::to_string_pretty(&outcome)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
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
