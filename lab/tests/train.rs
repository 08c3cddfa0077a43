//! A short training run on an easy (empty) map: behaviour cloning from the expert must beat the
//! untrained policy's return, a resumed run continues with PPO, and the exported f16 actor loads
//! as the shipped policy does.

use std::sync::Arc;

use candle_core::Device;
use navheads_controller::Actor;
use navheads_lab::eval::batch_actions;
use navheads_lab::train::ppo::PpoConfig;
use navheads_lab::train::{TrainConfig, Trainer};
use navheads_sim::curriculum::Curriculum;
use navheads_sim::{Terrain, TerrainConfig, VecEnv};

fn empty_map() -> TerrainConfig {
    TerrainConfig {
        cylinders: 0,
        boxes: 0,
        ..TerrainConfig::evaluation()
    }
}

/// Total reward of `actor`'s mean actions over 4 environments × 90 steps, goals 5 m away.
fn return_of(actor: &Actor, cfg: &TrainConfig) -> f64 {
    let terrain = Arc::new(Terrain::generate(empty_map()).unwrap());
    let mut envs = VecEnv::new(&cfg.env_config(), terrain, 4, 99, Curriculum::at(0.0)).unwrap();
    let dev = Device::Cpu;
    let mut total = 0.0;
    for _ in 0..90 {
        let actions = batch_actions(actor, &dev, envs.envs().iter()).unwrap();
        total += envs.step(&actions).iter().map(|r| r.reward).sum::<f64>();
    }
    total
}

#[test]
fn cloning_beats_the_untrained_policy_and_resumes_into_ppo() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        seed: 7,
        envs: 4,
        bc_rounds: 2,
        bc_steps: 40,
        bc_epochs: 3,
        bc_batch: 32,
        bc_learning_rate: 1e-3,
        ppo: PpoConfig {
            rollouts: 4,
            ..PpoConfig::default()
        },
        ..TrainConfig::default()
    };
    let untrained = return_of(&Actor::seeded(7, &Device::Cpu).unwrap(), &cfg);
    let mut trainer = Trainer::open(cfg.clone(), dir.path(), false, empty_map()).unwrap();
    trainer.run(|_| {}).unwrap();
    assert_eq!(trainer.state().bc_rounds_done, 2);
    let cloned = return_of(&trainer.models().actor, &cfg);
    assert!(
        cloned > untrained + 1.0,
        "cloned return {cloned:.2} vs untrained {untrained:.2}"
    );
    drop(trainer);

    // A second open without --resume refuses to overwrite; with it, the run goes on into PPO.
    assert!(Trainer::open(cfg.clone(), dir.path(), false, empty_map()).is_err());
    let more = TrainConfig {
        ppo_iterations: 1,
        ..cfg
    };
    let mut resumed = Trainer::open(more, dir.path(), true, empty_map()).unwrap();
    assert_eq!(resumed.state().bc_rounds_done, 2);
    resumed.run(|_| {}).unwrap();
    assert_eq!(resumed.state().ppo_iterations_done, 1);
    let csv = std::fs::read_to_string(dir.path().join("log.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        1 + 3,
        "header + 2 BC rounds + 1 PPO update"
    );
    assert!(csv.lines().last().unwrap().contains(",ppo,"));
    assert!(dir.path().join("curve.png").metadata().unwrap().len() > 1000);

    // The exported actor (f16) loads like the shipped policy and agrees with the trained one.
    let shipped = Actor::load(&dir.path().join("actor.safetensors"), "", &Device::Cpu).unwrap();
    let envs = envs(empty_map(), 2, 3, 0.0);
    assert_same_actions(&shipped, &resumed.models().actor, &envs, 0.02);
}

/// Environments of the default training config on `terrain`.
fn envs(terrain: TerrainConfig, n: usize, seed: u64, level: f64) -> VecEnv {
    let terrain = Arc::new(Terrain::generate(terrain).unwrap());
    let cfg = TrainConfig::default().env_config();
    VecEnv::new(&cfg, terrain, n, seed, Curriculum::at(level)).unwrap()
}

/// The two actors' mean actions on `envs` agree within `tolerance`.
fn assert_same_actions(a: &Actor, b: &Actor, envs: &VecEnv, tolerance: f32) {
    let a = batch_actions(a, &Device::Cpu, envs.envs().iter()).unwrap();
    let b = batch_actions(b, &Device::Cpu, envs.envs().iter()).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x[0] - y[0]).abs() < tolerance && (x[1] - y[1]).abs() < tolerance,
            "{x:?} vs {y:?}"
        );
    }
}

#[test]
fn init_actor_starts_the_run_from_that_actor() {
    let dir = tempfile::tempdir().unwrap();
    let shipped_path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../controller/policy/actor.safetensors"
    );
    let shipped = Actor::load(std::path::Path::new(shipped_path), "", &Device::Cpu).unwrap();
    let mut trainer =
        Trainer::open(TrainConfig::default(), dir.path(), false, empty_map()).unwrap();
    trainer
        .init_actor(std::path::Path::new(shipped_path))
        .unwrap();
    let envs = envs(TerrainConfig::evaluation(), 4, 5, 1.0);
    assert_same_actions(&shipped, &trainer.models().actor, &envs, 1e-5);
}
