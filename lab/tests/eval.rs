//! The evaluation protocol: fixed trials, metrics by hand, a deterministic planner run.

use std::sync::Arc;

use navheads_lab::eval::{
    EvalConfig, Metrics, PlannerDriver, Report, TrialResult, make_trials, run_trials, table,
};
use navheads_lab::planners;
use navheads_sim::{EnvConfig, Outcome, Terrain, TerrainConfig};

#[test]
fn trials_are_fixed_and_follow_the_protocol() {
    let terrain = Terrain::generate(TerrainConfig::evaluation()).unwrap();
    let cfg = EvalConfig {
        trials: 20,
        ..EvalConfig::default()
    };
    let a = make_trials(&cfg, &terrain);
    assert_eq!(a, make_trials(&cfg, &terrain));
    assert_eq!(a.len(), 80);
    for t in &a {
        let start = t.spawn.translation.vector;
        assert_eq!((start.x, start.y), (30.0, 30.0));
        assert!(((t.goal - start).norm() - t.distance).abs() < 1e-9);
        assert!((3.0..=57.0).contains(&t.goal.x) && (3.0..=57.0).contains(&t.goal.y));
        assert!(!terrain.occupied(t.goal));
    }
    let other = make_trials(&EvalConfig { seed: 43, ..cfg }, &terrain);
    assert_ne!(a, other);
}

#[test]
fn metrics_by_hand() {
    let r = |outcome, d0, path_length| TrialResult {
        distance: 5.0,
        outcome,
        d0,
        path_length,
        final_distance: 0.0,
        steps: 10,
        end: [0.0, 0.0],
    };
    let results = [
        r(Outcome::Success, 5.0, 6.25),
        r(Outcome::Success, 5.0, 4.0),
        r(Outcome::Collision, 5.0, 2.0),
        r(Outcome::Stall, 5.0, 1.0),
    ];
    let m = Metrics::of(Some(5.0), &results.iter().collect::<Vec<_>>());
    assert_eq!(
        (m.sr, m.cr, m.tr, m.stall, m.timeout),
        (0.5, 0.25, 0.25, 0.25, 0.0)
    );
    // SPL: (5/6.25 + 5/5) / 4.
    assert!((m.spl - (0.8 + 1.0) / 4.0).abs() < 1e-12);
    let report = Report::new("apf", &[5.0], &results);
    let text = table(&[report]);
    assert!(text.contains("| apf | 50.0 | 25.0 | 25.0 |"), "{text}");
}

#[test]
fn planner_runs_are_reproducible() {
    let terrain = Arc::new(Terrain::generate(TerrainConfig::evaluation()).unwrap());
    let cfg = EvalConfig {
        trials: 2,
        distances: vec![5.0],
        ..EvalConfig::default()
    };
    let trials = make_trials(&cfg, &terrain);
    let run = |name: &str| {
        let planners = (0..2)
            .map(|k| planners::by_name(name, k).unwrap())
            .collect();
        run_trials(
            &trials,
            &EnvConfig::default(),
            &terrain,
            2,
            &mut PlannerDriver { planners },
            |_| {},
        )
        .unwrap()
    };
    for name in ["apf", "mppi"] {
        let (a, b) = (run(name), run(name));
        assert_eq!(a, b, "{name}");
        assert_eq!(a.len(), 2);
        assert!(a.iter().all(|r| r.steps > 0 && r.d0 > 4.0));
    }
}
