//! Load at CI scale (`navheads-bench server --clients 64` is the full-size run): many robots at once
//! against one server with a short queue. Every answer is 200 or a documented refusal (429
//! `queue_full`, a 503), no episode is left stuck, and the server's counters agree with what the
//! robots were told. Loopback only; bounded by the robots' step count and request timeouts.

mod common;

use std::collections::BTreeMap;
use std::sync::Barrier;
use std::time::Duration;

use common::{TestServer, code, test_config};
use navheads_server::ServeConfig;
use serde_json::json;

const ROBOTS: usize = 16;
const STEPS: usize = 4;

#[test]
fn sixteen_robots_on_a_queue_of_two_get_answers_or_documented_refusals() {
    let t = TestServer::start(ServeConfig {
        queue: 2,
        max_episodes: ROBOTS,
        deadline: Duration::from_secs(60),
        ..test_config()
    });
    let t = &t;
    let ids: Vec<String> = (0..ROBOTS)
        .map(|i| t.create(json!({"instruction": format!("Robot {i}: follow the corridor.")})))
        .collect();
    let start = Barrier::new(ROBOTS);
    let start = &start;
    // Per robot: the status (and code) of each step it posted.
    let seen: Vec<Vec<(u16, String)>> = std::thread::scope(|s| {
        let robots: Vec<_> = ids
            .iter()
            .enumerate()
            .map(|(r, id)| {
                s.spawn(move || {
                    start.wait();
                    (0..STEPS)
                        .map(|k| {
                            let (status, v) =
                                t.step(id, (r * STEPS + k) as u8, k as f64 * 0.25, json!({}));
                            let code = if status == 200 {
                                String::new()
                            } else {
                                code(&v).to_string()
                            };
                            (status, code)
                        })
                        .collect()
                })
            })
            .collect();
        robots.into_iter().map(|h| h.join().unwrap()).collect()
    });

    let mut by_answer: BTreeMap<(u16, String), usize> = BTreeMap::new();
    for answer in seen.iter().flatten() {
        *by_answer.entry(answer.clone()).or_default() += 1;
    }
    for (status, code) in by_answer.keys() {
        let documented = match status {
            200 => true,
            429 => code == "queue_full",
            503 => ["deadline_exceeded", "not_ready", "shutting_down"].contains(&code.as_str()),
            _ => false,
        };
        assert!(
            documented,
            "undocumented answer {status} {code:?}: {by_answer:?}"
        );
    }
    let ok: usize = seen.iter().flatten().filter(|(s, _)| *s == 200).count();
    assert!(ok >= STEPS, "the worker served too little: {by_answer:?}");
    assert!(
        by_answer.keys().any(|(s, _)| *s == 429),
        "sixteen robots on a queue of two must see queue_full: {by_answer:?}"
    );

    // No episode is stuck: each holds exactly its answered steps and finishes at once.
    for (id, answers) in ids.iter().zip(&seen) {
        let served = answers.iter().filter(|(s, _)| *s == 200).count() as u64;
        let (_, view) = t.get(&format!("/v1/episodes/{id}"));
        assert_eq!(
            (view["frames"].as_u64(), view["next_step"].as_u64()),
            (Some(served), Some(served)),
            "{id}: {view}"
        );
        let (status, finished) = t.post(
            &format!("/v1/episodes/{id}/finish"),
            &json!({"success": false, "spl": 0.0}),
        );
        assert_eq!(status, 200, "{id} is stuck: {finished}");
        assert_eq!(finished["steps"].as_u64(), Some(served));
    }
    let (_, metrics) = t.get_text("/metrics");
    for needle in [
        format!("navheads_inference_steps_total {ok}\n"),
        "navheads_queue_depth 0\n".to_string(),
        "navheads_cached_frames 0\n".to_string(),
    ] {
        assert!(
            metrics.contains(&needle),
            "missing {needle:?} in\n{metrics}"
        );
    }
}
