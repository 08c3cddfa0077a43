//! Closed-loop evaluation: the expert driver reproduces the expert's own episodes, the blind
//! driver's prompt carries the fixed text instead of the instruction, a tiny random checkpoint
//! drives whole episodes, results repeat for a seed, bad flags are refused, and the head logs and
//! R2R files go through the study's label → select → sweep → compare.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use navheads_heads::log::{LogFormat, ReadOptions, read_logs, read_sidecar};
use navheads_lab::vla::eval::{
    Driver, EpisodeResult, deviation_for, evaluate_episode, gt_path, log_pose, r2r_episode,
    reference_points, spl, wilson,
};
use navheads_lab::vla::learner::{BLIND_INSTRUCTION, LearnerOptions, NavilaLearner};
use navheads_lab::vla::{
    Deviation, EpisodeConfig, EpisodeSpec, Policy, Split, frames_at, run_episode,
};
use navheads_model::{LoadOptions, Navila, TinySpec, make_tiny};
use navheads_sim::{Camera, LandmarkWorld};
use navheads_study::labels::{GtLabel, LabelerConfig, Labels, label_episode};
use navheads_study::r2r::R2rIndex;

fn tiny_checkpoint(dir: &Path) -> PathBuf {
    let path = dir.join("tiny");
    make_tiny(&path, &TinySpec::default()).unwrap();
    path
}

fn model_cfg(model: &Navila, max_steps: usize) -> EpisodeConfig {
    EpisodeConfig {
        image_size: model.config().vision.image_size as u32,
        max_steps,
        ..EpisodeConfig::default()
    }
}

fn lab(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_navheads-lab"))
        .args(args)
        .output()
        .unwrap()
}

fn read_results(out: &Path) -> (serde_json::Value, Vec<EpisodeResult>) {
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    let episodes = out.with_file_name(format!(
        "{}.episodes.jsonl",
        out.file_stem().unwrap().to_string_lossy()
    ));
    let rows = std::fs::read_to_string(episodes)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (summary, rows)
}

#[test]
fn metrics_follow_their_definitions() {
    assert_eq!(spl(false, 3.0, 5.0), 0.0);
    assert_eq!(spl(true, 5.0, 5.0), 1.0);
    assert_eq!(spl(true, 10.0, 5.0), 0.5);
    // Shorter than the expert (cut a corner): capped at 1.
    assert_eq!(spl(true, 4.0, 5.0), 1.0);
    // Wilson at 95 %: 0 of 10 → [0, 0.2775], 10 of 10 → [0.7225, 1], 5 of 10 → [0.2366, 0.7634].
    let close = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).abs() < 1e-4 && (a.1 - b.1).abs() < 1e-4;
    assert!(close(wilson(0, 10, 1.96), (0.0, 0.2775)));
    assert!(close(wilson(10, 10, 1.96), (0.7225, 1.0)));
    assert!(close(wilson(5, 10, 1.96), (0.2366, 0.7634)));
    assert_eq!(wilson(0, 0, 1.96), (0.0, 1.0));
    // The reference path: every 2 m along the route, start and end kept.
    let pts = reference_points(&[[0.0, 0.0], [5.0, 0.0], [5.0, 3.0]]);
    assert_eq!(
        pts,
        vec![[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [5.0, 1.0], [5.0, 3.0]]
    );
    // Habitat's frame: y up, the simulator's y along −z.
    let p = log_pose([1.5, 2.0, 0.3]);
    assert_eq!((p.x, p.y, p.z, p.yaw), (1.5, 0.0, -2.0, 0.3));
}

#[test]
fn the_expert_driver_reproduces_the_expert_on_the_same_seeds() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("expert.json");
    let o = lab(&[
        "vla-eval",
        "--split",
        "val",
        "--episodes",
        "20",
        "--driver",
        "expert",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (summary, rows) = read_results(&out);
    assert_eq!(rows.len(), 20);
    let cfg = EpisodeConfig::default();
    let mut successes = 0;
    for (i, row) in rows.iter().enumerate() {
        let r = run_episode(
            &cfg,
            EpisodeSpec::new(Split::Val, i as u64),
            &mut Policy::Expert { noise: 0.0 },
            None,
        )
        .unwrap();
        assert_eq!(
            (row.world_seed, row.success, row.steps, row.path_m),
            (r.world_seed, r.success, r.steps.len(), r.driven_m)
        );
        assert_eq!(row.spl, if r.success { 1.0 } else { 0.0 });
        successes += usize::from(r.success);
    }
    assert_eq!(summary["summary"]["successes"], successes);
    // What the expert reaches on validation worlds (50 of 50 measured on the first 50).
    assert!(successes >= 19, "{successes} of 20");
}

#[test]
fn the_blind_driver_gets_the_fixed_text_instead_of_the_instruction() {
    let model = Navila::embedded_tiny().unwrap();
    let cfg = model_cfg(&model, 5);
    let spec = EpisodeSpec::new(Split::Val, 3);
    let expert = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, None).unwrap();
    let world = LandmarkWorld::generate(expert.world.clone()).unwrap();
    let camera = Camera::new(LandmarkWorld::camera_config(cfg.image_size)).unwrap();
    let poses: Vec<_> = expert
        .steps
        .iter()
        .map(|s| navheads_lab::vla::episode::pose2(s.pose))
        .collect();
    let frames = frames_at(&world, &camera, cfg.image_size, &poses, 2);
    let mut seeing = NavilaLearner::new(&model, LearnerOptions::default());
    let mut blind = NavilaLearner::new(
        &model,
        LearnerOptions {
            blind: true,
            ..LearnerOptions::default()
        },
    );
    let a = seeing.step(&frames, &expert.instruction).unwrap();
    let b = blind.step(&frames, &expert.instruction).unwrap();
    assert_ne!(a.prompt_token_ids, b.prompt_token_ids);
    assert_eq!(
        a.prompt_token_ids,
        model.layout(&expert.instruction).unwrap().token_ids
    );
    assert_eq!(
        b.prompt_token_ids,
        model.layout(BLIND_INSTRUCTION).unwrap().token_ids
    );
    // The blind prompt's task is the fixed text, and the instruction appears nowhere.
    let text = |ids: &[i64]| {
        let ids: Vec<u32> = ids.iter().filter(|&&t| t >= 0).map(|&t| t as u32).collect();
        model.tokenizer().decode(&ids).unwrap()
    };
    let (seen, blank) = (text(&a.prompt_token_ids), text(&b.prompt_token_ids));
    assert!(seen.contains(&format!(
        "Your assigned task is: \"{}\"",
        expert.instruction
    )));
    assert!(blank.contains(&format!("Your assigned task is: \"{BLIND_INSTRUCTION}\"")));
    assert!(!blank.contains(&expert.instruction));
    // Whatever the episode's instruction, the blind driver sees the same prompt.
    let c = blind.step(&frames, "stop at the red box").unwrap();
    assert_eq!(b.prompt_token_ids, c.prompt_token_ids);
    assert_eq!(b.text, c.text);
}

#[test]
fn a_tiny_random_checkpoint_drives_whole_episodes_reproducibly() {
    let model = Navila::embedded_tiny().unwrap();
    let cfg = model_cfg(&model, 25);
    let run = || {
        let mut learner = NavilaLearner::new(
            &model,
            LearnerOptions {
                tap_all_heads: true,
                keep_outputs: true,
                ..LearnerOptions::default()
            },
        );
        (0..3)
            .map(|i| {
                let spec = EpisodeSpec::new(Split::Test, i);
                let dev = Some(Deviation::wrong_turn(4));
                let e =
                    evaluate_episode(&cfg, spec, Driver::Model, Some(&mut learner), dev).unwrap();
                assert_eq!(e.outputs.len(), e.record.steps.len());
                assert!(e.record.stopped || e.record.steps.len() == 25);
                // Forced steps still ran the model (its answer overridden).
                assert!(e.record.steps.len() < 5 || e.record.steps[4].injected);
                let heads = model.num_layers() * model.num_heads();
                assert!(e.outputs.iter().all(|o| o.attention.heads.len() == heads
                    && o.attention.frames == 8
                    && o.attention.values.len() == heads * 8 * o.attention.tokens));
                (
                    e.result,
                    e.outputs.iter().map(|o| o.text.clone()).collect::<Vec<_>>(),
                )
            })
            .collect::<Vec<_>>()
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b);
    for (r, _) in &a {
        assert_eq!(r.driver, Driver::Model);
        assert_eq!(r.never_stopped, !r.stopped);
        assert!(r.injected_steps == 5 || r.steps < 9, "{r:?}");
    }
}

#[test]
fn each_frame_is_encoded_once() {
    let model = Navila::embedded_tiny().unwrap();
    let cfg = model_cfg(&model, 12);
    let mut learner = NavilaLearner::new(&model, LearnerOptions::default());
    let e = evaluate_episode(
        &cfg,
        EpisodeSpec::new(Split::Val, 1),
        Driver::Model,
        Some(&mut learner),
        None,
    )
    .unwrap();
    // At most the black pad and one frame per step.
    assert!(learner.frames_encoded <= e.record.steps.len() + 1);
    assert_eq!(learner.steps, e.record.steps.len());
}

#[test]
fn bad_flags_are_refused_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.json");
    let out = out.to_str().unwrap();
    let base = ["vla-eval", "--split", "val", "--out", out];
    let cases: [(&[&str], &str); 6] = [
        (&["--episodes", "2"], "needs --model"),
        (&["--episodes", "0", "--driver", "expert"], "--episodes"),
        (
            &["--episodes", "1", "--driver", "expert", "--log-heads", "x"],
            "--log-heads",
        ),
        (&["--episodes", "2", "--driver", "robot"], "robot"),
        (
            &[
                "--episodes",
                "1",
                "--model",
                "/no/such/dir",
                "--driver",
                "blind",
            ],
            "loading the model",
        ),
        (
            &[
                "--episodes",
                "1",
                "--driver",
                "expert",
                "--deviation",
                "sideways",
            ],
            "sideways",
        ),
    ];
    for (extra, expect) in cases {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        let o = lab(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(err.contains(expect), "{args:?}: {err}");
    }
}

/// The labeler on the expert's own trajectories through the R2R files written for them: most clean
/// episodes are all normal, and a forced wrong turn is labelled anomalous far more often.
#[test]
fn the_labeler_finds_injected_deviations_in_the_written_episodes() {
    let cfg = EpisodeConfig::default();
    let dir = tempfile::tempdir().unwrap();
    let (mut clean, mut clean_anomalous) = (0usize, 0usize);
    let (mut deviated, mut deviated_flagged) = (0usize, 0usize);
    for i in 0..40 {
        let spec = EpisodeSpec::new(Split::Val, i);
        for dev in [
            None,
            deviation_for(
                navheads_lab::vla::eval::DeviationChoice::WrongTurn,
                Some(5),
                spec,
            ),
        ] {
            let r = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, dev).unwrap();
            // Read the reference path back from an R2R file, as `study label` does.
            let path = dir.path().join(format!("{i}-{}.json", dev.is_some()));
            std::fs::write(
                &path,
                serde_json::json!({"episodes": [r2r_episode(&r)]}).to_string(),
            )
            .unwrap();
            let index = R2rIndex::read(&[&path]).unwrap();
            let reference = index.get(&r.world_seed.to_string()).unwrap();
            // Positions after each step: the next step's pose, the final pose last.
            let traj: Vec<_> = r
                .steps
                .iter()
                .enumerate()
                .map(|(t, s)| {
                    let next = r.steps.get(t + 1).map_or(r.final_pose, |n| n.pose);
                    let p = log_pose(next);
                    (
                        navheads_model::answer_action(&s.executed).kind,
                        [p.x, p.y, p.z],
                    )
                })
                .collect();
            let labels =
                label_episode(&reference.reference_path, &traj, &LabelerConfig::default()).unwrap();
            match dev {
                None => {
                    clean += 1;
                    clean_anomalous += usize::from(labels.labels.contains(&GtLabel::Anomaly));
                }
                Some(_) => {
                    deviated += 1;
                    // Anomalous within the wrong leg or the steps right after it.
                    let window = 5..(5 + 10).min(labels.labels.len());
                    deviated_flagged +=
                        usize::from(window.clone().any(|t| labels.labels[t] == GtLabel::Anomaly));
                }
            }
        }
        // The teacher path ends with stop and holds a location per forward.
        let r = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, None).unwrap();
        let gt: navheads_study::r2r::GtPath = serde_json::from_value(gt_path(&r)).unwrap();
        assert_eq!(gt.actions.last(), Some(&0));
        assert_eq!(gt.locations.len(), gt.forward_steps + 1);
        gt.trajectory().unwrap();
    }
    eprintln!(
        "clean episodes with an anomaly: {clean_anomalous} of {clean}; wrong turns labelled: {deviated_flagged} of {deviated}"
    );
    // Measured: 5 of 40 clean episodes (routes that double back, where the labeler's nearest
    // waypoint jumps ahead), 29 of 40 wrong turns (the rest turned toward the next waypoint).
    assert!(clean_anomalous * 4 <= clean, "{clean_anomalous} of {clean}");
    assert!(
        deviated_flagged * 5 >= deviated * 3,
        "{deviated_flagged} of {deviated}"
    );
    assert!(deviated_flagged >= 3 * clean_anomalous);
}

/// vla-eval --log-heads on a tiny random checkpoint, then the study's stages on what it wrote,
/// in process (the functions `navheads study` runs) and, where the `navheads` binary is built
/// beside this test, through its command line.
#[test]
fn the_study_reads_the_logged_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let logs = dir.path().join("logs");
    let out = dir.path().join("model.json");
    let o = lab(&[
        "vla-eval",
        "--model",
        ckpt.to_str().unwrap(),
        "--split",
        "test",
        "--episodes",
        "4",
        "--deviation",
        "mixed",
        "--max-steps",
        "20",
        "--log-heads",
        logs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (summary, rows) = read_results(&out);
    assert_eq!(rows.len(), 4);
    assert_eq!(summary["image_size"], 384);
    let model = Navila::load_dir(&ckpt, &LoadOptions::default()).unwrap();
    let heads = model.num_layers() * model.num_heads();
    // One log and one sidecar per episode; every step in both.
    let episodes: Vec<_> = read_logs(
        std::slice::from_ref(&logs),
        Some(LogFormat::Navheads),
        ReadOptions {
            heads: None,
            matrices: true,
        },
    )
    .unwrap()
    .collect::<Result<_, _>>()
    .unwrap();
    assert_eq!(episodes.len(), 4);
    for (ep, row) in episodes.iter().zip(&rows) {
        assert_eq!(ep.episode_id, row.episode_id);
        assert_eq!(ep.steps.len(), row.steps);
        assert_eq!(ep.spl, Some(row.spl));
        let side = read_sidecar(logs.join(format!("{}.heads.safetensors", ep.episode_id))).unwrap();
        assert_eq!(side.heads.len(), heads);
        for s in &ep.steps {
            assert_eq!(s.heads.len(), heads);
            let m = s.heads.values().next().unwrap().matrix.as_ref().unwrap();
            assert_eq!(m.frames, 8);
            assert!(m.tokens > 0);
        }
    }
    // label → select → sweep → compare, as the study's subcommands run them.
    let r2r = R2rIndex::read(&[logs.join("sim.json.gz")]).unwrap();
    assert_eq!(r2r.len(), 4);
    let read = |heads: Option<BTreeSet<_>>| {
        read_logs(
            std::slice::from_ref(&logs),
            None,
            ReadOptions {
                heads,
                matrices: false,
            },
        )
        .unwrap()
    };
    let labelled =
        navheads_study::study::label(&r2r, read(Some(BTreeSet::new())), &LabelerConfig::default())
            .unwrap();
    assert!(labelled.missing.is_empty());
    assert_eq!(
        labelled.rows.len(),
        rows.iter().map(|r| r.steps).sum::<usize>()
    );
    let labels = Labels::from_rows(&labelled.rows);
    let ranking = navheads_study::study::select(read(None), &labels, None, 20);
    // These seeds give both classes (the random model drives off its route): select has
    // something to rank.
    let c = labelled.counts;
    eprintln!("{c:?}");
    assert!(c.normal_steps > 0 && c.anomaly_steps > 0, "{c:?}");
    let ranking = ranking.unwrap();
    assert!(!ranking.ranking.is_empty() && ranking.k >= 1);
    let order = ranking.head_order();
    let set = navheads_study::study::study_set(
        read(Some(order.iter().copied().collect())),
        &labels,
        &order,
    )
    .unwrap();
    let swept =
        navheads_study::study::sweep(&set, &navheads_study::sweep::SweepGrid::default(), &|_| {})
            .unwrap();
    let config = swept.best.detector_config();
    let set = navheads_study::study::study_set(
        read(Some(config.heads.iter().copied().collect())),
        &labels,
        &config.heads,
    )
    .unwrap();
    let cmp = navheads_study::study::compare(&set, &config).unwrap();
    assert!(cmp.to_markdown().contains("Ours"));

    // The same through `navheads study`, where that binary is built beside this test.
    let navheads = std::env::current_exe()
        .unwrap()
        .parent()
        .and_then(Path::parent)
        .map(|d| d.join("navheads"));
    let Some(navheads) = navheads.filter(|p| p.exists()) else {
        eprintln!("navheads not built: the command-line pass is skipped");
        return;
    };
    let d = dir.path();
    let study = |args: &[&str]| {
        let o = Command::new(&navheads)
            .arg("study")
            .args(args)
            .current_dir(d)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    study(&[
        "label",
        "--episodes",
        "logs/sim.json.gz",
        "--logs",
        "logs",
        "--out",
        "labels.jsonl",
    ]);
    study(&[
        "select",
        "--logs",
        "logs",
        "--labels",
        "labels.jsonl",
        "--out",
        "heads.json",
    ]);
    study(&[
        "sweep",
        "--logs",
        "logs",
        "--labels",
        "labels.jsonl",
        "--heads",
        "heads.json",
        "--out",
        "best.json",
    ]);
    study(&[
        "compare",
        "--logs",
        "logs",
        "--labels",
        "labels.jsonl",
        "--config",
        "best.json",
        "--out-md",
        "compare.md",
    ]);
    assert!(d.join("compare.md").exists());
}

/// The labeler against the reference path's waypoint spacing, on 40 val seeds (run with
/// `--ignored --nocapture`; lab/README.md has its output).
#[test]
#[ignore]
fn reference_spacing_scan() {
    let cfg = EpisodeConfig::default();
    for spacing in [0.25, 1.0, 1.5, 2.0, 3.0, 4.0] {
        let (mut ca, mut df, mut n) = (0, 0, 0);
        for i in 0..40 {
            let spec = EpisodeSpec::new(Split::Val, i);
            for wrong in [false, true] {
                let dev = wrong.then(|| Deviation::wrong_turn(5));
                let r = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, dev).unwrap();
                let reference: Vec<[f64; 3]> =
                    navheads_lab::vla::eval::reference_points_every(&r.route.path, spacing)
                        .into_iter()
                        .map(|p| navheads_lab::vla::eval::habitat(p[0], p[1]))
                        .collect();
                let traj: Vec<_> = r
                    .steps
                    .iter()
                    .enumerate()
                    .map(|(t, s)| {
                        let next = r.steps.get(t + 1).map_or(r.final_pose, |n| n.pose);
                        let p = log_pose(next);
                        (
                            navheads_model::answer_action(&s.executed).kind,
                            [p.x, p.y, p.z],
                        )
                    })
                    .collect();
                let l = label_episode(&reference, &traj, &LabelerConfig::default()).unwrap();
                if wrong {
                    n += 1;
                    df += usize::from(
                        (5..15.min(l.labels.len())).any(|t| l.labels[t] == GtLabel::Anomaly),
                    );
                } else {
                    ca += usize::from(l.labels.contains(&GtLabel::Anomaly));
                }
            }
        }
        eprintln!("spacing {spacing}: clean with anomaly {ca}/{n}, wrong turns flagged {df}/{n}");
    }
}

#[test]
fn the_command_gives_the_same_results_and_logs_twice() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let run = |name: &str| {
        let logs = dir.path().join(format!("{name}-logs"));
        let out = dir.path().join(format!("{name}.json"));
        let o = lab(&[
            "vla-eval",
            "--model",
            ckpt.to_str().unwrap(),
            "--split",
            "val",
            "--first",
            "7",
            "--episodes",
            "2",
            "--driver",
            "blind",
            "--deviation",
            "push",
            "--max-steps",
            "12",
            "--log-heads",
            logs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&logs)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        files.sort();
        let episodes = std::fs::read(dir.path().join(format!("{name}.episodes.jsonl"))).unwrap();
        (episodes, files)
    };
    let (a, b) = (run("a"), run("b"));
    assert_eq!(a.0, b.0);
    assert_eq!(
        a.1.iter().map(|f| &f.0).collect::<Vec<_>>(),
        [
            "1000007.heads.safetensors",
            "1000007.jsonl",
            "1000008.heads.safetensors",
            "1000008.jsonl",
            "sim.json.gz",
            "sim_gt.json.gz"
        ]
    );
    for (x, y) in a.1.iter().zip(&b.1) {
        if x.0.ends_with(".safetensors") {
            // The sidecar's metadata map is written in hash order: compare what it holds.
            let read = |run: &str| {
                read_sidecar(dir.path().join(format!("{run}-logs")).join(&x.0)).unwrap()
            };
            assert_eq!(read("a"), read("b"), "{}", x.0);
        } else {
            assert!(x.1 == y.1, "{} differs between two runs", x.0);
        }
    }
    // The blind log's header names the text the model saw.
    let header = String::from_utf8_lossy(&a.1[1].1);
    assert!(header.contains(&format!("\"instruction\":\"{BLIND_INSTRUCTION}\"")));
}

/// `vla-data --learner`: the checkpoint drives about 1 − β of the steps, the expert labels every
/// step, and a replay of the executed answers retraces the poses (the manifest trains as any
/// other). β = 1 is the expert alone.
#[test]
fn dagger_collection_through_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = tiny_checkpoint(dir.path());
    let size = Navila::load(ckpt.to_str().unwrap(), &LoadOptions::default())
        .unwrap()
        .config()
        .vision
        .image_size
        .to_string();
    let run = |beta: &str, name: &str| {
        let out = dir.path().join(name);
        let o = lab(&[
            "vla-data",
            "--split",
            "train",
            "--first",
            "500",
            "--episodes",
            "3",
            "--max-steps",
            "12",
            "--learner",
            ckpt.to_str().unwrap(),
            "--image-size",
            &size,
            "--beta",
            beta,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        navheads_lab::vla::VlaDataset::open(&out).unwrap()
    };
    let mixed = run("0.5", "dagger.jsonl");
    let steps: Vec<_> = mixed.episodes().iter().flat_map(|e| &e.steps).collect();
    let learner = steps
        .iter()
        .filter(|s| s.source == navheads_lab::vla::Source::Learner)
        .count();
    assert!(
        learner > 0 && learner < steps.len(),
        "{learner} of {} steps by the learner",
        steps.len()
    );
    assert!(mixed.episodes().iter().all(|e| e.beta == Some(0.5)));
    assert!(
        steps
            .iter()
            .all(|s| s.answer.starts_with("The next action is")
                || s.answer.starts_with("I think I should stop"))
    );
    let expert = run("1", "expert.jsonl");
    assert!(
        expert
            .episodes()
            .iter()
            .flat_map(|e| &e.steps)
            .all(|s| s.source == navheads_lab::vla::Source::Expert)
    );
    mixed.sample(0, 0).unwrap();

    let out = dir.path().join("refused.jsonl");
    for (flag, value) in [("--noise", "0.2"), ("--image-size", "32")] {
        let refused = lab(&[
            "vla-data",
            "--split",
            "train",
            "--episodes",
            "1",
            "--learner",
            ckpt.to_str().unwrap(),
            flag,
            value,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!refused.status.success(), "{flag} {value}");
        assert!(String::from_utf8_lossy(&refused.stderr).contains(flag));
    }
}
