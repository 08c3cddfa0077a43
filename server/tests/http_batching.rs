//! Batched steps over loopback HTTP: eight episodes that differ in everything a step depends on
//! (instruction length, history length, detector heads, decoding, a rollback's ban) step together
//! on a server that batches (`max_batch` 8, a slow worker so every round's requests queue up
//! together) and, one request at a time, on a server that does not (`max_batch` 1). Every answer
//! must be the same, to 1e-5 in the floats, and the last round must have run as one batch of 8.

mod common;

use std::time::Duration;

use common::{TestServer, test_config};
use navheads_server::ServeConfig;
use serde_json::{Value, json};

/// What an episode does in one round.
#[derive(Clone, Copy)]
enum Act {
    Idle,
    /// An inference step; `free` decodes unconstrained, `attention` asks for the tapped matrices.
    Step {
        free: bool,
        attention: bool,
    },
    /// A frame only (`infer: false`).
    Frame,
    Rollback,
}

use Act::{Frame, Idle, Rollback};

const STEP: Act = Act::Step {
    free: false,
    attention: false,
};
const TAPPED: Act = Act::Step {
    free: false,
    attention: true,
};
const FREE: Act = Act::Step {
    free: true,
    attention: true,
};

struct Plan {
    instruction: &'static str,
    /// `[layer, head]` pairs of the episode's detector (the tiny model has 2 layers of 4 heads).
    heads: Value,
    /// Rounds; the last is the one checked to run as a single batch.
    acts: [Act; 5],
}

fn plans() -> Vec<Plan> {
    vec![
        Plan {
            instruction: "Stop.",
            heads: json!([[1, 0], [1, 1], [1, 2]]),
            acts: [Idle, Idle, Idle, Idle, TAPPED],
        },
        Plan {
            instruction: "Walk down the hallway past the two paintings, turn right at the end, go \
                          through the open door into the bedroom and stop next to the bed.",
            heads: json!([[1, 0], [1, 1], [1, 2]]),
            acts: [STEP, TAPPED, STEP, Idle, TAPPED],
        },
        Plan {
            instruction: "Go to the kitchen.",
            heads: json!([[0, 3]]),
            acts: [Frame, Frame, Frame, Frame, FREE],
        },
        Plan {
            instruction: "Turn around and wait by the stairs.",
            heads: json!([[1, 3], [0, 0]]),
            acts: [STEP, STEP, Rollback, Idle, TAPPED],
        },
        Plan {
            instruction: "Exit the room and go left.",
            heads: json!([[0, 0]]),
            acts: [STEP, Frame, TAPPED, STEP, TAPPED],
        },
        Plan {
            instruction: "Walk past the sofa, then take the second door on your left.",
            heads: json!([[1, 3], [0, 2], [1, 1]]),
            acts: [Frame, STEP, Idle, STEP, TAPPED],
        },
        Plan {
            instruction: "Go up the stairs and stop at the top.",
            heads: json!([[0, 1], [1, 2]]),
            acts: [STEP, STEP, STEP, STEP, TAPPED],
        },
        Plan {
            instruction: "Move forward until the table, then turn left twice.",
            heads: json!([[1, 1]]),
            acts: [Idle, Frame, Idle, Idle, TAPPED],
        },
    ]
}

/// The answer of one act (`Null` for idle).
fn act(t: &TestServer, id: &str, act: Act, round: usize, episode: usize) -> Value {
    let seed = (10 * round + episode) as u8;
    let x = round as f64 * 0.25;
    match act {
        Idle => Value::Null,
        Frame => t.step_ok(id, seed, x, json!({"infer": false})),
        Act::Step { free, attention } => {
            let decoding = if free { "free" } else { "constrained" };
            t.step_ok(
                id,
                seed,
                x,
                json!({"decoding": decoding, "return_attention": attention}),
            )
        }
        Rollback => {
            let (status, v) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
            assert_eq!(status, 200, "{v}");
            v
        }
    }
}

fn create_all(t: &TestServer, plans: &[Plan]) -> Vec<String> {
    plans
        .iter()
        .map(|p| {
            t.create(json!({
                "instruction": p.instruction,
                "detector": {"heads": p.heads, "window": 2, "patience": 4, "threshold": 0.95},
            }))
        })
        .collect()
}

/// A metric's value from the exposition (`0` when absent).
fn metric(t: &TestServer, name: &str) -> f64 {
    let (status, text) = t.get_text("/metrics");
    assert_eq!(status, 200);
    text.lines()
        .find_map(|line| line.strip_prefix(name)?.strip_prefix(' '))
        .map_or(0.0, |v| v.trim().parse().unwrap())
}

/// Equal, floats within 1e-5; `timing_ms` is not compared.
fn assert_close(batched: &Value, alone: &Value, at: &str) {
    match (batched, alone) {
        (Value::Number(b), Value::Number(a)) => {
            let (b, a) = (b.as_f64().unwrap(), a.as_f64().unwrap());
            assert!((b - a).abs() <= 1e-5, "{at}: {b} batched, {a} alone");
        }
        (Value::Array(b), Value::Array(a)) => {
            assert_eq!(b.len(), a.len(), "{at}: lengths");
            for (i, (b, a)) in b.iter().zip(a).enumerate() {
                assert_close(b, a, &format!("{at}[{i}]"));
            }
        }
        (Value::Object(b), Value::Object(a)) => {
            let keys = |o: &serde_json::Map<String, Value>| {
                o.keys()
                    .filter(|k| *k != "timing_ms")
                    .cloned()
                    .collect::<Vec<_>>()
            };
            assert_eq!(keys(b), keys(a), "{at}: fields");
            for k in keys(b) {
                assert_close(&b[&k], &a[&k], &format!("{at}.{k}"));
            }
        }
        _ => assert_eq!(batched, alone, "{at}"),
    }
}

#[test]
fn steps_of_eight_episodes_batched_together_answer_as_each_alone() {
    let plans = plans();
    let rounds = plans[0].acts.len();
    let alone = TestServer::start(ServeConfig {
        max_batch: 1,
        ..test_config()
    });
    let batched = TestServer::start(ServeConfig {
        max_batch: 8,
        queue: 8,
        // Long enough for every request of a round to reach the queue while the worker holds its
        // first job; the worker then takes them all at once.
        worker_delay: Duration::from_millis(1000),
        ..test_config()
    });
    let (_, model) = batched.get("/v1/model");
    assert_eq!(
        model["batching"],
        json!({"max_batch": 8, "batch_wait_ms": 0}),
        "{model}"
    );
    let (_, model) = alone.get("/v1/model");
    assert_eq!(model["batching"]["max_batch"], 1, "{model}");

    let alone_ids = create_all(&alone, &plans);
    let batched_ids = create_all(&batched, &plans);
    let mut banned = 0;
    let mut attention = 0;
    for round in 0..rounds {
        let expected: Vec<Value> = plans
            .iter()
            .zip(&alone_ids)
            .enumerate()
            .map(|(e, (p, id))| act(&alone, id, p.acts[round], round, e))
            .collect();
        let (batches, jobs) = (
            metric(&batched, "navheads_batches_total"),
            metric(&batched, "navheads_batch_size_sum"),
        );
        let got: Vec<Value> = std::thread::scope(|s| {
            let handles: Vec<_> = plans
                .iter()
                .zip(&batched_ids)
                .enumerate()
                .map(|(e, (p, id))| {
                    let t = &batched;
                    s.spawn(move || act(t, id, p.acts[round], round, e))
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (e, (g, x)) in got.iter().zip(&expected).enumerate() {
            assert_close(g, x, &format!("round {round}, episode {e}"));
            banned += usize::from(g.get("banned_answer").is_some());
            attention += usize::from(g.get("attention").is_some());
        }
        if round == rounds - 1 {
            assert_eq!(
                (
                    metric(&batched, "navheads_batches_total") - batches,
                    metric(&batched, "navheads_batch_size_sum") - jobs
                ),
                (1.0, 8.0),
                "the last round's eight steps ran as one batch"
            );
        }
    }
    // The rollback's ban travelled through the batch (its answer and the step after it).
    assert_eq!(banned, 2, "the rollback and the banned step");
    assert!(attention >= 10, "{attention} answers carried attention");
    let jobs = plans
        .iter()
        .flat_map(|p| p.acts)
        .filter(|a| matches!(a, Act::Step { .. } | Frame))
        .count();
    let (_, text) = alone.get_text("/metrics");
    let ones = format!("navheads_batch_size_bucket{{le=\"1.0\"}} {jobs}");
    assert!(
        text.lines().any(|l| l == ones),
        "every job of the unbatched server ran alone ({ones}):\n{text}"
    );
}

#[test]
fn batch_wait_holds_a_step_for_company_that_comes_and_a_lone_step_no_longer() {
    let t = TestServer::start(ServeConfig {
        max_batch: 8,
        batch_wait: Duration::from_millis(500),
        ..test_config()
    });
    let (_, model) = t.get("/v1/model");
    assert_eq!(model["batching"]["batch_wait_ms"], 500, "{model}");
    let ids: Vec<String> = ["Go left.", "Go right and stop."]
        .iter()
        .map(|i| t.create(json!({"instruction": i})))
        .collect();

    // Alone: it waits the whole 500 ms for company that never comes, then runs by itself.
    let lone = t.step_ok(&ids[0], 1, 0.0, json!({}));
    let waited = lone["timing_ms"]["queue"].as_f64().unwrap();
    assert!((490.0..5000.0).contains(&waited), "queued {waited} ms");
    assert_eq!(
        (
            metric(&t, "navheads_batches_total"),
            metric(&t, "navheads_batch_size_sum")
        ),
        (1.0, 1.0)
    );

    // A second step posted 100 ms after the first joins its batch.
    let answers: Vec<Value> = std::thread::scope(|s| {
        let first = s.spawn(|| t.step_ok(&ids[0], 2, 0.0, json!({})));
        std::thread::sleep(Duration::from_millis(100));
        let second = s.spawn(|| t.step_ok(&ids[1], 3, 0.0, json!({})));
        vec![first.join().unwrap(), second.join().unwrap()]
    });
    assert_eq!(
        (
            metric(&t, "navheads_batches_total"),
            metric(&t, "navheads_batch_size_sum")
        ),
        (2.0, 3.0),
        "the two steps ran as one batch: {answers:?}"
    );
}
