//! Instruction-following data: reproducible for a seed, instructions true of their routes, the
//! expert succeeding on validation worlds, answers that parse back to what was executed, disjoint
//! splits, the DAgger driver, and deviations that take the robot off the route.

use image::RgbImage;
use navheads_lab::vla::{
    ClauseKind, Deviation, EpisodeConfig, EpisodeRecord, EpisodeSpec, Learner, Move, NUM_FRAMES,
    Policy, Source, Split, VlaDataset, dagger_iteration, run_episode, write_manifest,
};
use navheads_model::parse_action;
use navheads_sim::{LandmarkConfig, LandmarkWorld};

fn expert_episode(split: Split, index: u64, noise: f64) -> EpisodeRecord {
    run_episode(
        &EpisodeConfig::default(),
        EpisodeSpec::new(split, index),
        &mut Policy::Expert { noise },
        None,
    )
    .unwrap()
}

#[test]
fn the_same_seed_gives_the_same_episode_and_frames() {
    let (a, b) = (
        expert_episode(Split::Train, 7, 0.2),
        expert_episode(Split::Train, 7, 0.2),
    );
    assert_eq!(a, b);
    assert_ne!(a, expert_episode(Split::Train, 8, 0.2));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.jsonl");
    write_manifest(&path, std::slice::from_ref(&a)).unwrap();
    let ds = VlaDataset::open(&path).unwrap();
    assert_eq!(ds.episodes(), std::slice::from_ref(&a));
    let t = a.steps.len() - 1;
    let (s1, s2) = (ds.sample(0, t).unwrap(), ds.sample(0, t).unwrap());
    assert_eq!(s1, s2);
    assert_eq!(s1.frames.len(), NUM_FRAMES);
    assert!(s1.frames.iter().all(|f| f.dimensions() == (64, 64)));
    assert_eq!(
        (s1.instruction.as_str(), s1.answer.as_str()),
        (a.instruction.as_str(), a.steps[t].answer.as_str())
    );
    // Step 0: seven black pads, then the first view.
    let s0 = ds.sample(0, 0).unwrap();
    assert!(
        s0.frames[..7]
            .iter()
            .all(|f| f.pixels().all(|p| p.0 == [0, 0, 0]))
    );
    assert!(s0.frames[7].pixels().any(|p| p.0 != [0, 0, 0]));
    assert!(ds.sample(0, a.steps.len()).is_err() && ds.sample(1, 0).is_err());
}

#[test]
fn every_instruction_is_true_of_its_route() {
    let mut turns = [0usize; 2];
    let mut clauses = 0;
    for index in 0..60 {
        let r = expert_episode(Split::Train, index, 0.0);
        let world = LandmarkWorld::generate(LandmarkConfig::seeded(r.world_seed)).unwrap();
        r.route
            .check(&world)
            .unwrap_or_else(|e| panic!("episode {index}: {e}: {:?}", r.instruction));
        assert!((1..=3).contains(&r.route.clauses.len()));
        for c in &r.route.clauses {
            clauses += 1;
            match c.kind {
                ClauseKind::Turn(navheads_lab::vla::Side::Left) => turns[0] += 1,
                ClauseKind::Turn(navheads_lab::vla::Side::Right) => turns[1] += 1,
                _ => {}
            }
        }
        assert_eq!(r.instruction, r.route.instruction);
    }
    println!(
        "{clauses} clauses, {} left turns, {} right turns",
        turns[0], turns[1]
    );
    assert!(turns[0] > 0 && turns[1] > 0, "turns {turns:?}");
}

#[test]
fn the_expert_succeeds_on_validation_worlds() {
    let episodes: Vec<EpisodeRecord> = (0..50)
        .map(|i| expert_episode(Split::Val, i, 0.0))
        .collect();
    let success = episodes.iter().filter(|r| r.success).count();
    let steps: usize = episodes.iter().map(|r| r.steps.len()).sum();
    let collided: usize = episodes
        .iter()
        .map(|r| r.steps.iter().filter(|s| s.collided).count())
        .sum();
    println!(
        "expert on 50 val episodes: {success} successes, {:.1} steps per episode, {collided} cut-short moves",
        steps as f64 / 50.0
    );
    for r in episodes.iter().filter(|r| !r.success) {
        println!(
            "  failed: seed {} {:?}: {} steps, stopped {}, {:.2} m from the goal",
            r.world_seed,
            r.instruction,
            r.steps.len(),
            r.stopped,
            r.final_distance_m
        );
    }
    assert!(success >= 48, "{success} of 50");
    // Success means the stop came within 1.0 m of the goal, facing it; on the way the
    // robot went by every landmark the instruction names within 1.5 m.
    for r in episodes.iter().filter(|r| r.success) {
        let last = r.steps.last().unwrap();
        assert!(last.answer == Move::Stop.answer() && r.final_distance_m <= 1.0);
        let world = LandmarkWorld::generate(r.world.clone()).unwrap();
        let goal = world.find(r.route.goal()).unwrap();
        let to_goal = goal.center() - nalgebra::Vector2::new(r.final_pose[0], r.final_pose[1]);
        let facing =
            navheads_controller::geometry::wrap_angle(to_goal.y.atan2(to_goal.x) - r.final_pose[2]);
        assert!(facing.abs().to_degrees() <= 25.0 + 1e-6);
        for c in &r.route.clauses {
            let l = world.find(&c.landmark).unwrap();
            let nearest = r
                .steps
                .iter()
                .map(|s| l.distance(nalgebra::Vector2::new(s.pose[0], s.pose[1])))
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest <= 1.5,
                "{}: {nearest:.2} m from the {}",
                r.instruction,
                c.landmark
            );
        }
    }
}

#[test]
fn every_answer_parses_back_to_the_executed_action() {
    for index in 0..20 {
        let r = expert_episode(Split::Train, index, 0.3);
        let mut noisy = 0;
        for s in &r.steps {
            for text in [&s.answer, &s.executed] {
                let action = parse_action(text).unwrap();
                assert_eq!(&Move::from_action(&action).answer(), text);
                assert!(navheads_model::ANSWERS.contains(&text.as_str()), "{text:?}");
            }
            match s.source {
                Source::Expert => assert_eq!(s.answer, s.executed),
                Source::Noise => noisy += 1,
                other => panic!("{other:?} in an expert episode"),
            }
        }
        // Replaying the executed actions from the start reproduces every recorded pose.
        let world = LandmarkWorld::generate(r.world.clone()).unwrap();
        let exec = EpisodeConfig::default().executor;
        let mut pose = navheads_lab::vla::episode::pose2(r.route.start);
        for s in &r.steps {
            assert_eq!(navheads_lab::vla::episode::pose2(s.pose), pose);
            let mv = Move::from_action(&parse_action(&s.executed).unwrap());
            pose =
                navheads_lab::vla::episode::canonical(&exec.execute(world.terrain(), &pose, mv).0);
        }
        assert!(noisy <= r.steps.len());
    }
}

#[test]
fn splits_use_disjoint_world_seeds() {
    let ranges: Vec<_> = Split::ALL
        .iter()
        .map(|s| s.world_seed(0)..=s.world_seed(999_999))
        .collect();
    for (i, a) in ranges.iter().enumerate() {
        for b in &ranges[i + 1..] {
            assert!(
                a.end() < b.start() || b.end() < a.start(),
                "{a:?} and {b:?}"
            );
        }
    }
    for s in Split::ALL {
        assert_eq!(Split::of_seed(s.world_seed(123)), Some(s));
    }
    let r = expert_episode(Split::Test, 3, 0.0);
    assert_eq!((r.split, r.world_seed), (Split::Test, 2_000_003));
    assert!(std::panic::catch_unwind(|| Split::Train.world_seed(1_000_000)).is_err());
}

/// Turns left 30° at every step, checking what it is shown.
struct Spinner {
    calls: usize,
}

impl Learner for Spinner {
    fn answer(
        &mut self,
        frames: &[RgbImage],
        instruction: &str,
    ) -> Result<String, Box<dyn std::error::Error + Send + Sync>> {
        assert_eq!(frames.len(), NUM_FRAMES);
        assert!(frames.iter().all(|f| f.dimensions() == (64, 64)));
        assert!(!instruction.is_empty());
        self.calls += 1;
        Ok("The next action is turn left 30 degree.".into())
    }
}

#[test]
fn dagger_lets_the_learner_drive_and_the_expert_label() {
    let cfg = EpisodeConfig {
        max_steps: 12,
        ..EpisodeConfig::default()
    };
    let specs: Vec<_> = (0..3).map(|i| EpisodeSpec::new(Split::Train, i)).collect();
    let mut learner = Spinner { calls: 0 };
    let records = dagger_iteration(&cfg, &specs, &mut learner, 0.0).unwrap();
    assert_eq!(learner.calls, 36);
    for r in &records {
        assert_eq!(r.steps.len(), 12);
        assert!(!r.success && r.beta == Some(0.0));
        for s in &r.steps {
            assert_eq!(s.source, Source::Learner);
            assert_eq!(s.executed, Move::Left(30).answer());
        }
        // The robot only turns on the spot, and the expert's labels say how to get going.
        assert!(r.steps.iter().all(|s| s.pose[..2] == r.steps[0].pose[..2]));
        assert!(r.steps.iter().any(|s| s.answer != s.executed));
    }
    // With β = 1 the expert drives the whole episode, as an expert episode does.
    let mixed =
        dagger_iteration(&EpisodeConfig::default(), &specs[..1], &mut learner, 1.0).unwrap();
    let expert = expert_episode(Split::Train, 0, 0.0);
    assert_eq!(mixed[0].steps, expert.steps);
    assert_eq!(learner.calls, 36);
}

#[test]
fn deviations_take_the_robot_off_the_route() {
    let cfg = EpisodeConfig::default();
    // Per deviation kind: episodes where it raised the peak distance to the route (over the
    // next 6 steps) by more than 0.3 m and left the route, of those checked.
    let (mut raised, mut checked, mut recovered) = ([0usize; 2], 0, 0);
    for index in 0..20 {
        let spec = EpisodeSpec::new(Split::Val, index);
        let clean = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, None).unwrap();
        if clean.steps.len() < 12 {
            continue;
        }
        checked += 1;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(index);
        for (k, dev) in [Deviation::wrong_turn(4), Deviation::push(4, &mut rng)]
            .into_iter()
            .enumerate()
        {
            let r = run_episode(&cfg, spec, &mut Policy::Expert { noise: 0.0 }, Some(dev)).unwrap();
            assert_eq!(
                r.steps[..4],
                clean.steps[..4],
                "the same before the deviation"
            );
            assert!(r.steps[4].injected && !r.steps[3].injected);
            let peak = |rec: &EpisodeRecord| {
                rec.steps[4..rec.steps.len().min(11)]
                    .iter()
                    .map(|s| s.route_distance_m)
                    .fold(0.0, f64::max)
            };
            if peak(&r) > peak(&clean) + 0.3 && r.steps.iter().any(|s| !s.on_route) {
                raised[k] += 1;
            }
            recovered += usize::from(r.success);
            if let Deviation::WrongTurn { .. } = dev {
                assert!(r.steps[4..9].iter().all(|s| s.source == Source::Injected));
                assert!(r.steps[9..].iter().all(|s| !s.injected));
            }
            // The ground-truth geodesic distance exists wherever A* reaches the goal.
            let with = r.steps.iter().filter(|s| s.geodesic_m.is_some()).count();
            assert!(
                with * 10 >= r.steps.len() * 9,
                "{with} of {}",
                r.steps.len()
            );
        }
    }
    println!(
        "of {checked} episodes, the distance to the route raised by a wrong turn in {}, by a push in {}; {recovered} of {} deviated episodes still succeeded",
        raised[0],
        raised[1],
        2 * checked
    );
    assert!(checked >= 12);
    assert!(
        raised.iter().all(|&n| n * 10 >= checked * 8),
        "{raised:?} of {checked}"
    );
}

#[test]
fn the_command_writes_a_manifest_and_a_preview() {
    let dir = tempfile::tempdir().unwrap();
    let (out, preview) = (dir.path().join("val.jsonl"), dir.path().join("preview"));
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_navheads-lab"))
        .args([
            "vla-data",
            "--split",
            "val",
            "--episodes",
            "3",
            "--first",
            "5",
        ])
        .args([
            "--noise",
            "0.1",
            "--deviation",
            "push",
            "--deviation-step",
            "3",
        ])
        .arg("--out")
        .arg(&out)
        .arg("--preview")
        .arg(&preview)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let ds = VlaDataset::open(&out).unwrap();
    assert_eq!(ds.len(), 3);
    for (k, r) in ds.episodes().iter().enumerate() {
        assert_eq!((r.split, r.index, r.noise), (Split::Val, 5 + k as u64, 0.1));
        assert!(matches!(
            r.deviation,
            Some(Deviation::Push { at_step: 3, .. })
        ));
        assert!(r.steps.len() <= 3 || r.steps[3].injected);
    }
    assert!(preview.join("episode0.txt").exists() && preview.join("episode0_step00.png").exists());
    let strip = image::open(preview.join("episode0_step00.png")).unwrap();
    assert_eq!((strip.width(), strip.height()), (8 * (256 + 2), 256));
}

/// `--world-landmarks` and `--route-landmarks` set the worlds and routes (a single goal among at
/// most two landmarks here); bad ranges are refused by name.
#[test]
fn the_command_draws_the_worlds_and_routes_it_is_told() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("small.jsonl");
    let run = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_navheads-lab"))
            .args(["vla-data", "--split", "train", "--episodes", "6"])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let ok = run(&["--world-landmarks", "1-2", "--route-landmarks", "1"]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let ds = VlaDataset::open(&out).unwrap();
    assert_eq!(ds.len(), 6);
    for r in ds.episodes() {
        assert_eq!((r.world.min_landmarks, r.world.max_landmarks), (1, 2));
        let world = LandmarkWorld::generate(r.world.clone()).unwrap();
        assert!((1..=2).contains(&world.landmarks().len()));
        assert_eq!(r.route.clauses.len(), 1, "{}", r.instruction);
    }
    for (flag, value) in [
        ("--world-landmarks", "3-1"),
        ("--world-landmarks", "0"),
        ("--route-landmarks", "4"),
    ] {
        let bad = run(&[flag, value]);
        let stderr = String::from_utf8_lossy(&bad.stderr);
        assert!(
            !bad.status.success() && stderr.contains(flag),
            "{flag} {value}: {stderr}"
        );
    }
}

#[test]
fn the_trainer_reads_the_episodes_the_command_writes() {
    use navheads_lab::vla::{EpisodeSource, SampleSource};
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("train.jsonl");
    let records: Vec<EpisodeRecord> = (0..2)
        .map(|i| expert_episode(Split::Train, i, 0.0))
        .collect();
    write_manifest(&manifest, &records).unwrap();

    // Every step of every episode is a sample, in order, the dataset's own.
    let source = EpisodeSource::open(&manifest).unwrap();
    let dataset = VlaDataset::open(&manifest).unwrap();
    let steps: usize = records.iter().map(|r| r.steps.len()).sum();
    assert_eq!(source.len(), steps);
    let last = records[0].steps.len() - 1;
    assert_eq!(
        source.sample(last).unwrap(),
        dataset.sample(0, last).unwrap()
    );
    assert_eq!(
        source.sample(last + 1).unwrap(),
        dataset.sample(1, 0).unwrap()
    );
    assert!(source.sample(steps).is_err());

    // `train-vla --data` tells this manifest from a PNG one by its first line and trains on it.
    let out = dir.path().join("run");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_navheads-lab"))
        .args([
            "train-vla",
            "--steps",
            "1",
            "--batch",
            "2",
            "--val-every",
            "1",
        ])
        .arg("--data")
        .arg(&manifest)
        .arg("--val")
        .arg(&manifest)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("model/llm/config.json").exists());
}
