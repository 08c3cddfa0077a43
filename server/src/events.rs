//! The live view of episodes: every episode's events in a journal and each listener's
//! [`EventStream`], behind `GET /v1/episodes` (the list) and `GET /v1/episodes/{id}/events`
//! (Server-Sent Events, `crate::http::live`). Format: `docs/http-contract.md#live-events`.
//!
//! How it stays off the step's path:
//!
//! - Each episode has an [`EventHub`] beside it, outside the episode's lock, so a listener never
//!   holds what a step needs (a step takes the episode with `try_lock` and would answer 409 if a
//!   listener held it). The hub's own mutex is held only to push or copy `Arc`s.
//! - Publishing builds the wire event and pushes it into the journal (what a late client is sent
//!   first) and a [`broadcast`] channel. Nothing is serialised on the step's path: each event is
//!   turned into JSON once, by the first listener that sends it, and shared by the others.
//! - A listener's buffer is bounded ([`LISTENER_BUFFER`] events in the broadcast ring). A listener
//!   that falls further behind does not hold the sender back: it loses its place, gets a `resync`
//!   event and the whole journal again.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{SystemTime, UNIX_EPOCH};

use tokio::sync::{broadcast, watch};

use crate::api::{
    Attention, CameraFrame, CreateEpisodeResponse, EpisodeEvent, EpisodeStatus, EpisodeSummary,
    FinishEvent, FinishRequest, FinishResponse, Pose, Resync, RollbackResponse, StepEvent,
    StepResponse,
};
use crate::config::TRACE_CAP;

/// Events one listener may fall behind before it is resynchronised. A step is one `step` and one
/// `camera` event, so this is 32 steps: minutes of a real robot, and a listener that slow is
/// better served the state again than every step it missed.
pub const LISTENER_BUFFER: usize = 64;
/// Events a late client is sent first: the latest ones, as many as the episode's trace keeps.
pub const JOURNAL_CAP: usize = TRACE_CAP;
/// Episodes the server no longer holds that the list and the stream still show.
pub const RECENT_REMOVED: usize = 16;

/// An event once published: the wire value and its JSON, made by the first listener that sends it.
#[derive(Debug)]
pub struct Published {
    event: EpisodeEvent,
    json: OnceLock<Result<String, String>>,
}

impl Published {
    fn new(event: EpisodeEvent) -> Arc<Self> {
        Arc::new(Published {
            event,
            json: OnceLock::new(),
        })
    }

    /// The event's name (the SSE `event:` line).
    pub fn name(&self) -> &'static str {
        self.event.name()
    }

    /// The event's data as JSON, serialised once for every listener; the error if it cannot be.
    pub fn json(&self) -> Result<&str, &str> {
        match self
            .json
            .get_or_init(|| self.event.data_json().map_err(|e| e.to_string()))
        {
            Ok(data) => Ok(data),
            Err(e) => Err(e),
        }
    }
}

/// What a hub keeps: the summary, the latest events, the latest camera frame.
#[derive(Debug)]
struct Journal {
    summary: EpisodeSummary,
    events: VecDeque<Arc<Published>>,
    /// Only the latest frame is kept: the page shows the current view, and a late client should
    /// not be sent hundreds of images.
    camera: Option<Arc<Published>>,
    /// No event follows (finished or removed).
    ended: bool,
}

/// One episode's events: its journal and its listeners.
#[derive(Debug)]
pub struct EventHub {
    journal: Mutex<Journal>,
    tx: broadcast::Sender<Arc<Published>>,
}

/// What a new listener starts from: everything so far, and the channel of what follows.
struct Subscription {
    replay: VecDeque<Arc<Published>>,
    rx: broadcast::Receiver<Arc<Published>>,
    ended: bool,
}

/// One listener's events: the episode so far, then each event as it is published, up to the one
/// that ends the stream. A listener that falls more than [`LISTENER_BUFFER`] events behind gets a
/// `resync` event and the episode so far again.
pub struct EventStream {
    hub: Arc<EventHub>,
    rx: broadcast::Receiver<Arc<Published>>,
    /// Sent before anything live: the replay of a new or resynchronised listener.
    pending: VecDeque<Arc<Published>>,
    /// Nothing follows what is pending.
    done: bool,
}

impl EventStream {
    /// The next event, waiting for it; `None` after the last. Cancel-safe: an event is taken only
    /// when it is returned.
    pub async fn next(&mut self) -> Option<Arc<Published>> {
        loop {
            if let Some(event) = self.pending.pop_front() {
                return Some(event);
            }
            if self.done {
                return None;
            }
            match self.rx.recv().await {
                Ok(event) => {
                    self.done = event.event.ends_stream();
                    return Some(event);
                }
                Err(broadcast::error::RecvError::Lagged(missed)) => {
                    let Subscription {
                        mut replay,
                        rx,
                        ended,
                    } = self.hub.subscribe();
                    replay.push_front(Published::new(EpisodeEvent::Resync(Resync { missed })));
                    self.pending = replay;
                    self.rx = rx;
                    self.done = ended;
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    }

    /// The episode's hub.
    pub fn hub(&self) -> &Arc<EventHub> {
        &self.hub
    }
}

fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl EventHub {
    /// The hub of a new episode, from the settings its creation answered.
    pub fn new(created: &CreateEpisodeResponse) -> Arc<Self> {
        let now = now_unix_ms();
        let summary = EpisodeSummary {
            episode_id: created.episode_id.clone(),
            instruction: created.instruction.clone(),
            status: EpisodeStatus::Active,
            removed: false,
            detector: created.detector.clone(),
            tokens: Vec::new(),
            created_unix_ms: now,
            updated_unix_ms: now,
            steps: 0,
            frames_posted: 0,
            anomalies_fired: 0,
            rollbacks: 0,
            anomaly: None,
        };
        let (tx, _) = broadcast::channel(LISTENER_BUFFER);
        Arc::new(EventHub {
            journal: Mutex::new(Journal {
                summary,
                events: VecDeque::new(),
                camera: None,
                ended: false,
            }),
            tx,
        })
    }

    fn journal(&self) -> MutexGuard<'_, Journal> {
        // Every critical section leaves the journal whole (pushes and counter updates), so a
        // panic elsewhere cannot leave it torn.
        self.journal
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    pub fn summary(&self) -> EpisodeSummary {
        self.journal().summary.clone()
    }

    /// Whether the instruction's token labels are still unknown (the worker then makes them).
    pub fn needs_tokens(&self) -> bool {
        self.journal().summary.tokens.is_empty()
    }

    /// Sets the instruction's token labels and tells the listeners with an `episode` event.
    pub fn set_tokens(&self, tokens: Vec<String>) {
        let mut j = self.journal();
        j.summary.tokens = tokens;
        let _ = self
            .tx
            .send(Published::new(EpisodeEvent::Episode(j.summary.clone())));
    }

    /// Journals and sends `event`; `ends` marks the last one. With nobody listening the send is
    /// a no-op, and the journal push is a move of one `Arc`.
    fn publish(j: &mut Journal, tx: &broadcast::Sender<Arc<Published>>, event: EpisodeEvent) {
        let published = Published::new(event);
        if j.events.len() == JOURNAL_CAP {
            j.events.pop_front();
        }
        j.events.push_back(Arc::clone(&published));
        j.summary.updated_unix_ms = now_unix_ms();
        if tx.receiver_count() > 0 {
            let _ = tx.send(published);
        }
    }

    /// A step's answer with the pose it was posted with; `attention` (the detector heads'
    /// matrices) for an inference step, and the posted image.
    pub fn step(
        &self,
        pose: Pose,
        answer: &StepResponse,
        attention: Option<Attention>,
        image: Option<String>,
    ) {
        let step = answer.step;
        let inference = answer.action.is_some();
        let event = StepEvent {
            pose,
            answer: StepResponse {
                attention: attention.or_else(|| answer.attention.clone()),
                ..answer.clone()
            },
        };
        let mut j = self.journal();
        j.summary.frames_posted += 1;
        if inference {
            j.summary.steps += 1;
            j.summary.anomaly = answer.anomaly;
            if answer.anomaly.is_some_and(|a| a.fired) {
                j.summary.anomalies_fired += 1;
            }
        }
        let event = if inference {
            EpisodeEvent::Step(event)
        } else {
            EpisodeEvent::Frame(event)
        };
        Self::publish(&mut j, &self.tx, event);
        if let Some(camera) = image.and_then(|posted| camera_frame(step, posted)) {
            let camera = Published::new(EpisodeEvent::Camera(camera));
            j.camera = Some(Arc::clone(&camera));
            if self.tx.receiver_count() > 0 {
                let _ = self.tx.send(camera);
            }
        }
    }

    pub fn rollback(&self, answer: &RollbackResponse) {
        let mut j = self.journal();
        j.summary.rollbacks += 1;
        j.summary.anomaly = None;
        Self::publish(&mut j, &self.tx, EpisodeEvent::Rollback(answer.clone()));
    }

    pub fn finish(&self, outcome: FinishRequest, summary: &FinishResponse) {
        let mut j = self.journal();
        j.summary.status = EpisodeStatus::Finished;
        j.ended = true;
        let event = EpisodeEvent::Finish(FinishEvent {
            outcome,
            summary: summary.clone(),
        });
        Self::publish(&mut j, &self.tx, event);
    }

    /// The server no longer holds the episode: a `removed` event, once.
    pub fn removed(&self) {
        let mut j = self.journal();
        if j.summary.removed {
            return;
        }
        j.summary.removed = true;
        j.ended = true;
        let event = EpisodeEvent::Removed(j.summary.clone());
        Self::publish(&mut j, &self.tx, event);
    }

    fn is_removed(&self) -> bool {
        self.journal().summary.removed
    }

    /// A new listener's stream: the episode so far, then what follows.
    pub fn stream(self: &Arc<Self>) -> EventStream {
        let Subscription { replay, rx, ended } = self.subscribe();
        EventStream {
            hub: Arc::clone(self),
            rx,
            pending: replay,
            done: ended,
        }
    }

    /// The stream so far (`episode`, the journal, the latest camera frame) and a receiver of what
    /// follows, taken under one lock so nothing is missed or sent twice.
    fn subscribe(&self) -> Subscription {
        let j = self.journal();
        let mut replay = VecDeque::with_capacity(j.events.len() + 2);
        replay.push_back(Published::new(EpisodeEvent::Episode(j.summary.clone())));
        replay.extend(j.events.iter().cloned());
        // The frame goes before a final finish or removed event, so the stream ends on that.
        if let Some(camera) = &j.camera {
            let at = replay.len() - usize::from(j.ended);
            replay.insert(at, Arc::clone(camera));
        }
        Subscription {
            replay,
            rx: self.tx.subscribe(),
            ended: j.ended,
        }
    }
}

/// The frame as the stream sends it: base64 without a `data:` prefix, with its media type.
fn camera_frame(step: u64, mut posted: String) -> Option<CameraFrame> {
    let trimmed_end = posted.trim_end().len();
    posted.truncate(trimmed_end);
    let start = posted.len() - posted.trim_start().len();
    let start = match posted[start..].strip_prefix("data:") {
        Some(rest) => rest
            .find(";base64,")
            .map_or(start, |i| start + "data:".len() + i + ";base64,".len()),
        None => start,
    };
    posted.drain(..start);
    // The image decoded as PNG or JPEG before the step ran, so its signature is one of the two.
    let media_type = if posted.starts_with("iVBORw0KGgo") {
        "image/png"
    } else if posted.starts_with("/9j/") {
        "image/jpeg"
    } else {
        return None;
    };
    Some(CameraFrame {
        step,
        media_type: media_type.into(),
        data: posted,
    })
}

/// Every episode's hub: the ones the server holds and the [`RECENT_REMOVED`] latest it no longer
/// does. Also what tells open streams that the server is shutting down.
#[derive(Debug)]
pub struct EventRegistry {
    hubs: Mutex<VecDeque<(String, Arc<EventHub>)>>,
    closing: watch::Sender<bool>,
}

impl Default for EventRegistry {
    fn default() -> Self {
        EventRegistry {
            hubs: Mutex::new(VecDeque::new()),
            closing: watch::Sender::new(false),
        }
    }
}

impl EventRegistry {
    fn hubs(&self) -> MutexGuard<'_, VecDeque<(String, Arc<EventHub>)>> {
        self.hubs
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Adds a new episode's hub. `held` says whether the server still holds an episode.
    pub fn register(&self, hub: Arc<EventHub>, held: impl Fn(&str) -> bool) -> Arc<EventHub> {
        let mut hubs = self.hubs();
        let id = hub.summary().episode_id;
        hubs.push_back((id, Arc::clone(&hub)));
        prune(&mut hubs, held);
        hub
    }

    pub fn get(&self, id: &str) -> Option<Arc<EventHub>> {
        self.hubs()
            .iter()
            .find(|(hub_id, _)| hub_id == id)
            .map(|(_, hub)| Arc::clone(hub))
    }

    /// Newest first, the held episodes before the removed ones.
    pub fn list(&self, held: impl Fn(&str) -> bool) -> Vec<EpisodeSummary> {
        let mut hubs = self.hubs();
        prune(&mut hubs, held);
        let mut summaries: Vec<EpisodeSummary> =
            hubs.iter().rev().map(|(_, hub)| hub.summary()).collect();
        summaries.sort_by_key(|s| s.removed);
        summaries
    }

    /// Ends every open stream (the server is draining: it waits for open connections to close).
    pub fn close(&self) {
        self.closing.send_replace(true);
    }

    /// Turns true when the server begins to drain.
    pub fn closing(&self) -> watch::Receiver<bool> {
        self.closing.subscribe()
    }
}

/// Marks the hubs of episodes the server no longer holds as removed, and drops the oldest removed
/// ones beyond [`RECENT_REMOVED`].
fn prune(hubs: &mut VecDeque<(String, Arc<EventHub>)>, held: impl Fn(&str) -> bool) {
    for (id, hub) in hubs.iter() {
        if !held(id) {
            hub.removed();
        }
    }
    let mut removed = hubs.iter().filter(|(_, h)| h.is_removed()).count();
    hubs.retain(|(_, h)| {
        let drop = removed > RECENT_REMOVED && h.is_removed();
        removed -= usize::from(drop);
        !drop
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::{Action, ActionKind, Anomaly, AnomalyState, DetectorConfig, TimingMs};

    fn hub() -> Arc<EventHub> {
        hub_of("ep-1")
    }

    fn hub_of(id: &str) -> Arc<EventHub> {
        EventHub::new(&CreateEpisodeResponse {
            episode_id: id.into(),
            instruction: "go".into(),
            detector: DetectorConfig::default(),
            record_heads: Default::default(),
            ban_after_rollback: true,
            max_frames: 500,
            log_error: None,
        })
    }

    fn answer(step: u64, fired: bool) -> StepResponse {
        StepResponse {
            step,
            frames: step as usize + 1,
            action: Some(Action {
                kind: ActionKind::Stop,
                distance_m: None,
                angle_deg: None,
                raw_text: "The next action is stop.".into(),
                fallback: false,
            }),
            anomaly: Some(Anomaly {
                state: if fired {
                    AnomalyState::Anomaly
                } else {
                    AnomalyState::Normal
                },
                fired,
                r_t: Some(1.0),
                e_t: 0.5,
                consecutive: usize::from(fired),
            }),
            checkpoint: None,
            banned_answer: None,
            timing_ms: TimingMs::default(),
            attention: None,
            replayed: false,
        }
    }

    const PNG: &str = "iVBORw0KGgoAAAANSUhEUgAAAAIAAAACCAIAAAD91JpzAAAAEklEQVR4nGM4UaEhF7WAAUIBACQ6BQGeGTxoAAAAAElFTkSuQmCC";

    fn names(events: &VecDeque<Arc<Published>>) -> Vec<&'static str> {
        events.iter().map(|p| p.event.name()).collect()
    }

    #[test]
    fn a_late_listener_gets_the_episode_so_far_with_only_the_latest_frame() {
        let hub = hub();
        hub.step(Pose::default(), &answer(0, false), None, Some(PNG.into()));
        hub.step(
            Pose::default(),
            &answer(1, true),
            None,
            Some(format!("data:image/png;base64,{PNG}")),
        );
        let sub = hub.subscribe();
        assert_eq!(names(&sub.replay), ["episode", "step", "step", "camera"]);
        let EpisodeEvent::Camera(camera) = &sub.replay[3].event else {
            panic!("not a camera event");
        };
        assert_eq!((camera.step, camera.data.as_str()), (1, PNG));
        assert_eq!(camera.media_type, "image/png");
        let summary = hub.summary();
        assert_eq!((summary.steps, summary.anomalies_fired), (2, 1));
        assert!(!sub.ended);
    }

    #[test]
    fn the_stream_of_a_finished_episode_ends_on_its_finish() {
        let hub = hub();
        hub.step(Pose::default(), &answer(0, false), None, Some(PNG.into()));
        let finish = FinishRequest {
            success: true,
            spl: 0.5,
            extra: Default::default(),
        };
        hub.finish(
            finish,
            &FinishResponse {
                episode_id: "ep-1".into(),
                steps: 1,
                frames_posted: 1,
                anomalies_fired: 0,
                rollbacks: 0,
                log_path: None,
                log_error: None,
            },
        );
        let sub = hub.subscribe();
        assert_eq!(names(&sub.replay), ["episode", "step", "camera", "finish"]);
        assert!(sub.ended);
        hub.removed();
        hub.removed();
        let sub = hub.subscribe();
        assert_eq!(
            names(&sub.replay),
            ["episode", "step", "finish", "camera", "removed"]
        );
    }

    #[test]
    fn a_listener_that_falls_behind_loses_its_place_and_the_sender_does_not_wait() {
        let hub = hub();
        let mut sub = hub.subscribe();
        for step in 0..(LISTENER_BUFFER as u64 + 10) {
            hub.step(Pose::default(), &answer(step, false), None, None);
        }
        match sub.rx.try_recv() {
            Err(broadcast::error::TryRecvError::Lagged(missed)) => assert_eq!(missed, 10),
            other => panic!("expected a lag, got {other:?}"),
        }
        // The journal still holds every step for the resync.
        assert_eq!(hub.subscribe().replay.len(), 1 + LISTENER_BUFFER + 10);
    }

    #[tokio::test]
    async fn a_stream_resyncs_when_it_falls_behind_and_ends_on_the_last_event() {
        let hub = hub();
        hub.step(Pose::default(), &answer(0, false), None, None);
        let mut stream = hub.stream();
        assert_eq!(stream.next().await.map(|e| e.name()), Some("episode"));
        assert_eq!(stream.next().await.map(|e| e.name()), Some("step"));
        let behind = LISTENER_BUFFER as u64 + 3;
        for step in 1..=behind {
            hub.step(Pose::default(), &answer(step, false), None, None);
        }
        let resync = stream.next().await.unwrap();
        assert_eq!(
            (resync.name(), resync.json()),
            ("resync", Ok(r#"{"missed":3}"#))
        );
        hub.removed();
        let mut names = Vec::new();
        while let Some(event) = stream.next().await {
            names.push(event.name());
        }
        // The episode so far again (its first step and the ones missed), then the end.
        assert_eq!(names.len(), 1 + (1 + behind as usize) + 1, "{names:?}");
        assert_eq!((names[0], names[names.len() - 1]), ("episode", "removed"));
        assert!(stream.next().await.is_none());
    }

    #[test]
    fn the_journal_keeps_the_latest_events() {
        let hub = hub();
        for step in 0..(JOURNAL_CAP as u64 + 5) {
            hub.step(Pose::default(), &answer(step, false), None, None);
        }
        let replay = hub.subscribe().replay;
        assert_eq!(replay.len(), 1 + JOURNAL_CAP);
        let EpisodeEvent::Step(first) = &replay[1].event else {
            panic!("not a step");
        };
        assert_eq!(first.answer.step, 5);
        assert_eq!(hub.summary().steps, JOURNAL_CAP as u64 + 5);
    }

    #[test]
    fn camera_frames_keep_their_base64_and_name_their_type() {
        let jpeg = camera_frame(3, "  data:image/jpeg;base64,/9j/4AAQ \n".into()).unwrap();
        assert_eq!(
            (jpeg.media_type.as_str(), jpeg.data.as_str()),
            ("image/jpeg", "/9j/4AAQ")
        );
        assert!(camera_frame(3, "R0lGODlh".into()).is_none());
    }

    #[test]
    fn the_registry_keeps_the_held_episodes_and_the_latest_removed_ones() {
        let registry = EventRegistry::default();
        let make = |n: usize| hub_of(&format!("ep-{n}"));
        // Episodes 0 and 1 stay held; every other one is gone as soon as it is registered.
        let held = |id: &str| id == "ep-0" || id == "ep-1";
        for n in 0..(RECENT_REMOVED + 5) {
            registry.register(make(n), held);
        }
        let list = registry.list(held);
        assert_eq!(list.len(), RECENT_REMOVED + 2);
        assert_eq!(list[0].episode_id, "ep-1");
        assert_eq!(list[1].episode_id, "ep-0");
        assert!(list[2..].iter().all(|s| s.removed));
        assert_eq!(list[2].episode_id, format!("ep-{}", RECENT_REMOVED + 4));
        assert!(registry.get("ep-2").is_none(), "the oldest removed ones go");
    }
}
