//! The live view over loopback HTTP: `GET /v1/episodes/{id}/events` (Server-Sent Events) and `GET
//! /v1/episodes`, on the embedded tiny model, read by a plain SSE reader as a browser would.

mod common;

use std::io::{BufRead, BufReader};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::{TestServer, code, frame_b64, test_config};
use navheads_server::api::{EpisodeEvent, EpisodeList, RollbackResponse, StepResponse};
use serde_json::json;

const KEY: &str = "live-view-key";

fn keyed_server() -> TestServer {
    TestServer::start(navheads_server::ServeConfig {
        api_key: Some(KEY.into()),
        ..test_config()
    })
}

/// W = 1, P = 2, τ = 0.001 above: step 0 warms up, R_t > τ from step 1 on, so the alarm fires at
/// step 2 (as in `http_api.rs`).
fn forced_episode(t: &TestServer) -> String {
    t.create(json!({
        "instruction": "Walk past the sofa and stop at the door.",
        "detector": {"heads": [[1, 0], [0, 3]], "window": 1, "patience": 2, "threshold": 0.001},
    }))
}

/// An open event stream, read on its own thread; events arrive on a channel, `None` at its end.
struct Stream {
    events: mpsc::Receiver<Option<EpisodeEvent>>,
}

impl Stream {
    fn open(t: &TestServer, id: &str) -> Self {
        let response = t
            .raw("GET", &format!("/v1/episodes/{id}/events"))
            .set("Authorization", &format!("Bearer {KEY}"))
            .call()
            .expect("the stream opens");
        assert_eq!(response.status(), 200);
        assert_eq!(response.content_type(), "text/event-stream");
        Self::read(response.into_reader(), || {})
    }

    /// Reads `body` as SSE; `first` runs once on the thread before anything is read.
    fn read(
        body: Box<dyn std::io::Read + Send + Sync>,
        first: impl FnOnce() + Send + 'static,
    ) -> Self {
        let (tx, events) = mpsc::channel();
        std::thread::spawn(move || {
            first();
            let mut name = String::new();
            let mut data = String::new();
            for line in BufReader::new(body).lines() {
                let Ok(line) = line else { break };
                if line.is_empty() {
                    if !data.is_empty() {
                        let event = EpisodeEvent::parse(&name, &data).unwrap_or_else(|e| {
                            panic!("event {name:?} does not parse: {e}: {data}")
                        });
                        if tx.send(Some(event)).is_err() {
                            return;
                        }
                    }
                    name.clear();
                    data.clear();
                } else if let Some(v) = line.strip_prefix("event: ") {
                    name = v.to_string();
                } else if let Some(v) = line.strip_prefix("data: ") {
                    data.push_str(v);
                }
            }
            let _ = tx.send(None);
        });
        Stream { events }
    }

    /// The next event, failing after 60 s (the tiny model steps in well under a second).
    fn next(&self) -> Option<EpisodeEvent> {
        self.events
            .recv_timeout(Duration::from_secs(60))
            .expect("an event (or the stream's end) within 60 s")
    }

    fn expect(&self, name: &str) -> EpisodeEvent {
        let event = self
            .next()
            .unwrap_or_else(|| panic!("the stream ended before `{name}`"));
        assert_eq!(event.name(), name, "{event:?}");
        event
    }
}

#[test]
fn a_listener_sees_each_step_rollback_and_the_finish_as_they_happen() {
    let t = keyed_server();
    let id = forced_episode(&t);
    let stream = Stream::open(&t, &id);
    let EpisodeEvent::Episode(summary) = stream.expect("episode") else {
        unreachable!()
    };
    assert_eq!(summary.episode_id, id);
    assert!(summary.tokens.is_empty(), "no step has run yet");

    let mut answers: Vec<StepResponse> = Vec::new();
    for i in 0..3u8 {
        let answer = t.step_ok(&id, i * 40, f64::from(i), json!({}));
        answers.push(serde_json::from_value(answer).unwrap());
        if i == 0 {
            // The first step makes the token labels known.
            let EpisodeEvent::Episode(with_tokens) = stream.expect("episode") else {
                unreachable!()
            };
            assert!(!with_tokens.tokens.is_empty());
            assert!(
                with_tokens.tokens.concat().contains("sofa"),
                "{:?}",
                with_tokens.tokens
            );
        }
        let EpisodeEvent::Step(step) = stream.expect("step") else {
            unreachable!()
        };
        let answer = &answers[i as usize];
        assert_eq!(step.pose.x, f64::from(i));
        // The answer the robot got, with the detector heads' matrices it did not ask for.
        assert_eq!(step.answer.step, answer.step);
        assert_eq!(step.answer.action, answer.action);
        assert_eq!(step.answer.anomaly, answer.anomaly);
        assert_eq!(step.answer.checkpoint, answer.checkpoint);
        assert_eq!(step.answer.timing_ms, answer.timing_ms);
        assert!(answer.attention.is_none());
        let attention = step
            .answer
            .attention
            .expect("attention in every step event");
        assert_eq!(attention.heads, vec![[1, 0], [0, 3]]);
        assert_eq!(attention.values.len(), 2);
        assert_eq!(attention.values[0].len(), attention.frames);
        assert_eq!(attention.values[0][0].len(), attention.tokens);
        let EpisodeEvent::Camera(camera) = stream.expect("camera") else {
            unreachable!()
        };
        assert_eq!(camera.step, u64::from(i));
        assert_eq!(camera.media_type, "image/png");
        assert_eq!(camera.data, frame_b64(i * 40));
    }
    assert!(answers[2].anomaly.unwrap().fired);

    let (status, back) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200, "{back}");
    let back: RollbackResponse = serde_json::from_value(back).unwrap();
    let EpisodeEvent::Rollback(event) = stream.expect("rollback") else {
        unreachable!()
    };
    assert_eq!(event, back);

    t.step_ok(&id, 9, 0.0, json!({"infer": false}));
    let EpisodeEvent::Frame(frame) = stream.expect("frame") else {
        unreachable!()
    };
    assert!(frame.answer.action.is_none() && frame.answer.attention.is_none());
    stream.expect("camera");

    let (status, finished) = t.post(
        &format!("/v1/episodes/{id}/finish"),
        &json!({"success": false, "spl": 0.0}),
    );
    assert_eq!(status, 200, "{finished}");
    let EpisodeEvent::Finish(finish) = stream.expect("finish") else {
        unreachable!()
    };
    assert!(!finish.outcome.success);
    assert_eq!((finish.summary.steps, finish.summary.rollbacks), (3, 1));
    assert!(stream.next().is_none(), "the stream ends after the finish");
}

#[test]
fn a_late_listener_first_gets_the_episode_so_far_then_what_follows() {
    let t = keyed_server();
    let id = forced_episode(&t);
    for i in 0..3u8 {
        t.step_ok(&id, i, f64::from(i), json!({}));
    }
    let (status, _) = t.post_empty(&format!("/v1/episodes/{id}/rollback"));
    assert_eq!(status, 200);

    let stream = Stream::open(&t, &id);
    let EpisodeEvent::Episode(summary) = stream.expect("episode") else {
        unreachable!()
    };
    assert_eq!(
        (summary.steps, summary.anomalies_fired, summary.rollbacks),
        (3, 1, 1)
    );
    assert!(!summary.tokens.is_empty());
    for i in 0..3 {
        let EpisodeEvent::Step(step) = stream.expect("step") else {
            unreachable!()
        };
        assert_eq!(step.answer.step, i);
    }
    stream.expect("rollback");
    // Only the latest frame is kept for a late listener.
    let EpisodeEvent::Camera(camera) = stream.expect("camera") else {
        unreachable!()
    };
    assert_eq!((camera.step, camera.data), (2, frame_b64(2)));

    let answer: StepResponse = serde_json::from_value(t.step_ok(&id, 5, 0.0, json!({}))).unwrap();
    let EpisodeEvent::Step(live) = stream.expect("step") else {
        unreachable!()
    };
    assert_eq!(
        (live.answer.step, answer.step),
        (1, 1),
        "after the rollback to step 0"
    );
}

#[test]
fn the_stream_and_the_list_need_the_key_and_name_a_held_episode() {
    let t = keyed_server();
    let id = forced_episode(&t);
    for path in [format!("/v1/episodes/{id}/events"), "/v1/episodes".into()] {
        let (status, body) = match t.raw("GET", &path).call() {
            Err(ureq::Error::Status(status, r)) => {
                (status, r.into_json::<serde_json::Value>().unwrap())
            }
            other => panic!("{path} without the key: {other:?}"),
        };
        assert_eq!((status, code(&body)), (401, "unauthorized"), "{path}");
        let wrong = t
            .raw("GET", &path)
            .set("Authorization", "Bearer not-the-key")
            .call();
        assert!(matches!(wrong, Err(ureq::Error::Status(401, _))), "{path}");
    }
    let (status, body) = t.get("/v1/episodes/ep-none/events");
    assert_eq!((status, code(&body)), (404, "episode_not_found"));

    // The document lists the stream with its media type and its 404.
    let (_, doc) = t.get("/openapi.json");
    let events = &doc["paths"]["/v1/episodes/{id}/events"]["get"];
    assert!(
        events["responses"]["200"]["content"]["text/event-stream"].is_object(),
        "{events}"
    );
    assert!(events["responses"]["404"].is_object());
    assert!(doc["paths"]["/v1/episodes"]["get"]["responses"]["200"].is_object());
}

#[test]
fn the_list_shows_held_episodes_first_and_a_deleted_one_as_removed() {
    let t = keyed_server();
    let gone = forced_episode(&t);
    t.step_ok(&gone, 1, 0.0, json!({}));
    let kept = forced_episode(&t);
    let (status, _) = t.delete(&format!("/v1/episodes/{gone}"));
    assert_eq!(status, 204);

    let (status, list) = t.get("/v1/episodes");
    assert_eq!(status, 200, "{list}");
    let list: EpisodeList = serde_json::from_value(list).unwrap();
    let ids: Vec<(&str, bool)> = list
        .episodes
        .iter()
        .map(|e| (e.episode_id.as_str(), e.removed))
        .collect();
    assert_eq!(ids, [(kept.as_str(), false), (gone.as_str(), true)]);
    assert_eq!(list.episodes[1].steps, 1);

    // A removed episode's stream replays what it sent and ends.
    let stream = Stream::open(&t, &gone);
    for name in ["episode", "step", "camera", "removed"] {
        stream.expect(name);
    }
    assert!(stream.next().is_none());
}

/// A 384×384 PNG of noise, about 440 KB: big enough that the socket buffers cannot absorb what a
/// listener does not read.
fn noise_png_b64(seed: u32) -> String {
    use base64::Engine;
    let mut state = seed.wrapping_mul(2_654_435_761).max(1);
    let img = image::RgbImage::from_fn(384, 384, |_, _| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let [a, b, c, _] = state.to_le_bytes();
        image::Rgb([a, b, c])
    });
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
    base64::engine::general_purpose::STANDARD.encode(bytes.into_inner())
}

#[test]
fn a_listener_that_does_not_read_never_holds_a_step_back_and_is_resynchronised() {
    let t = keyed_server();
    let id = forced_episode(&t);
    // Opened, then not read until the steps are done.
    let (gate_tx, gate) = mpsc::channel::<()>();
    let response = t
        .raw("GET", &format!("/v1/episodes/{id}/events"))
        .set("Authorization", &format!("Bearer {KEY}"))
        .call()
        .unwrap();
    let stream = Stream::read(response.into_reader(), move || {
        let _ = gate.recv();
    });
    // Each frame is a `frame` and a ~440 KB `camera` event: 120 of them are ~50 MB, far past what
    // the sockets hold, so the server's side of the stream stops at the unread socket and its
    // buffer of 64 events overflows.
    let frames = 120;
    let image = noise_png_b64(7);
    let started = Instant::now();
    for i in 0..frames {
        let (status, v) = t.post(
            &format!("/v1/episodes/{id}/steps"),
            &json!({"image": image, "pose": {"x": f64::from(i), "y": 0.0, "yaw": 0.0}, "infer": false}),
        );
        assert_eq!(status, 200, "frame {i}: {v}");
    }
    let posting = started.elapsed();
    gate_tx.send(()).unwrap();

    // What the listener gets: the start of the stream, then a resync and the whole journal again
    // (again a resync if it falls behind during that replay too: each one starts over).
    stream.expect("episode");
    let mut missed = None;
    let mut last_frame_x = -1.0;
    loop {
        let Some(event) = stream.next() else {
            panic!("the stream ended")
        };
        match event {
            EpisodeEvent::Resync(r) => {
                assert!(r.missed > 0);
                missed.get_or_insert(r.missed);
                stream.expect("episode");
                last_frame_x = -1.0;
            }
            EpisodeEvent::Frame(f) => {
                assert!(f.pose.x > last_frame_x, "frames in order");
                last_frame_x = f.pose.x;
                if missed.is_some() && last_frame_x == f64::from(frames - 1) {
                    break;
                }
            }
            EpisodeEvent::Camera(_) => {}
            other => panic!("unexpected {other:?}"),
        }
    }
    assert!(missed.is_some(), "the unread listener was resynchronised");
    eprintln!("{frames} frames posted in {posting:?} with a listener that did not read");
}

#[test]
fn shutdown_ends_open_streams_instead_of_waiting_for_them() {
    let t = keyed_server();
    let id = forced_episode(&t);
    let stream = Stream::open(&t, &id);
    stream.expect("episode");
    let started = Instant::now();
    let TestServer { server, .. } = t;
    server.shutdown().expect("a clean drain");
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "the drain took {:?}",
        started.elapsed()
    );
    assert!(stream.next().is_none(), "the stream ended with the server");
}
