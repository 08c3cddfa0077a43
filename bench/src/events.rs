//! The live view's cost on the step path (`overhead --listeners N`): after each tapped step, what
//! `post_step` does for the episode's event stream (build the step event with the detector heads'
//! matrices and the posted frame, journal it, hand it to the listeners), timed inside the step,
//! with N listener threads, each reading the episode's `EventStream` and taking each event's JSON
//! as the SSE handler does.

use std::time::Instant;

use anyhow::Result;
use base64::Engine;
use navheads_api::{Anomaly, CreateEpisodeResponse, DetectorConfig, Pose, StepResponse, TimingMs};
use navheads_heads::FrameInstructionMatrix;
use navheads_model::{StepOutput, answer_action};
use navheads_server::{EventHub, wire_attention};

/// An episode hub with its listeners.
pub struct EventsProbe {
    hub: std::sync::Arc<EventHub>,
    image: String,
    listeners: Vec<std::thread::JoinHandle<u64>>,
}

impl EventsProbe {
    /// A hub for an episode of `detector`, `listeners` threads reading it, and `frame` as the
    /// posted image (base64 PNG, as a robot posts it).
    pub fn new(
        detector: &DetectorConfig,
        listeners: usize,
        frame: &image::RgbImage,
    ) -> Result<Self> {
        let hub = EventHub::new(&CreateEpisodeResponse {
            episode_id: "bench".into(),
            instruction: crate::frames::INSTRUCTION.into(),
            detector: detector.clone(),
            record_heads: Default::default(),
            ban_after_rollback: true,
            max_frames: 500,
            log_error: None,
        });
        let listeners = (0..listeners)
            .map(|_| {
                let mut stream = hub.stream();
                let runtime = tokio::runtime::Builder::new_current_thread().build()?;
                Ok(std::thread::spawn(move || {
                    runtime.block_on(async move {
                        let mut bytes = 0u64;
                        while let Some(event) = stream.next().await {
                            bytes += event.json().map_or(0, str::len) as u64;
                        }
                        bytes
                    })
                }))
            })
            .collect::<Result<_>>()?;
        let mut png = std::io::Cursor::new(Vec::new());
        frame.write_to(&mut png, image::ImageFormat::Png)?;
        Ok(EventsProbe {
            hub,
            image: base64::engine::general_purpose::STANDARD.encode(png.into_inner()),
            listeners,
        })
    }

    /// Publishes one step as `post_step` does; returns the time it took, ms. The posted image is
    /// copied before the clock starts: the server moves the request's own string.
    pub fn publish(
        &self,
        step: u64,
        out: &StepOutput,
        heads: &[(usize, usize)],
        matrices: &[FrameInstructionMatrix],
        anomaly: Anomaly,
    ) -> f64 {
        let image = self.image.clone();
        let started = Instant::now();
        let attention = wire_attention(heads, matrices);
        let answer = StepResponse {
            step,
            frames: 8,
            action: Some(answer_action(&out.text)),
            anomaly: Some(anomaly),
            checkpoint: None,
            banned_answer: None,
            timing_ms: TimingMs::default(),
            attention: None,
            replayed: false,
        };
        self.hub
            .step(Pose::default(), &answer, Some(attention), Some(image));
        started.elapsed().as_secs_f64() * 1e3
    }

    /// Ends the episode's stream (as the server does when it no longer holds the episode), then
    /// the listeners; the bytes of JSON they took.
    pub fn finish(self) -> u64 {
        self.hub.removed();
        self.listeners
            .into_iter()
            .map(|l| l.join().unwrap_or(0))
            .sum()
    }
}
