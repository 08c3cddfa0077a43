//! The DAgger teacher on the training terrain: A* on the known map, followed with a lookahead,
//! must reach most goals without touching anything.

use std::sync::Arc;

use navheads_lab::train::expert::{ClearanceMap, Expert, ExpertConfig};
use navheads_sim::curriculum::Curriculum;
use navheads_sim::{EnvConfig, Outcome, Terrain, TerrainConfig, VecEnv};

#[test]
fn expert_reaches_goals_on_the_training_terrain() {
    let terrain = Arc::new(Terrain::generate(TerrainConfig::training()).unwrap());
    let map = ClearanceMap::new(&terrain, ExpertConfig::default()).unwrap();
    let mut envs = VecEnv::new(&EnvConfig::default(), terrain, 20, 5, Curriculum::at(1.0)).unwrap();
    let mut experts = vec![Expert::default(); 20];
    let mut outcomes = Vec::new();
    for _ in 0..700 {
        let actions: Vec<[f32; 2]> = experts
            .iter_mut()
            .zip(envs.envs())
            .map(|(x, e)| x.act(&map, &e.pose(), e.goal()))
            .collect();
        for (k, r) in envs.step(&actions).iter().enumerate() {
            if let Some(o) = r.outcome {
                outcomes.push(o);
                experts[k].reset();
            }
        }
    }
    let count = |o: Outcome| outcomes.iter().filter(|&&x| x == o).count();
    println!(
        "{} episodes: {} success, {} collision, {} stall, {} timeout",
        outcomes.len(),
        count(Outcome::Success),
        count(Outcome::Collision),
        count(Outcome::Stall),
        count(Outcome::Timeout)
    );
    assert!(outcomes.len() >= 20);
    assert!(count(Outcome::Success) as f64 >= 0.9 * outcomes.len() as f64);
}
