//! `navheads serve`: the HTTP action API (see `navheads_server` and `docs/http-contract.md`).

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use navheads_heads::config::DetectorConfigFile;
use navheads_heads::{DetectorConfig, Direction};
use navheads_model::ImageLimits;
use navheads_server::{ModelChoice, ServeConfig};

use navheads_heads::config::parse_head_list;

use crate::device_args::DeviceArgs;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Checkpoint directory or hub id (e.g. a8cheng/navila-llama3-8b-8f). Without it the server runs
    /// an embedded tiny model built at start-up, whose actions are meaningless.
    #[arg(long)]
    model: Option<String>,
    #[command(flatten)]
    device: DeviceArgs,
    /// Address to listen on (loopback by default; expose deliberately).
    #[arg(long, default_value_t = ServeConfig::default().bind)]
    bind: SocketAddr,
    /// Detector config file: the wire form {"heads", "window", "patience", "threshold", "direction"?}
    /// or the best_config.json of `navheads study sweep`.
    #[arg(long, conflicts_with_all = ["heads", "window", "patience", "threshold", "direction"])]
    detector: Option<PathBuf>,
    /// Navigation heads as LAYER:HEAD,… (default: the paper's 21:12,16:1,14:1).
    #[arg(long)]
    heads: Option<String>,
    /// W: past steps in R_t's rolling mean (default 10).
    #[arg(long)]
    window: Option<usize>,
    /// P: consecutive suspicious steps before the alarm (default 9).
    #[arg(long)]
    patience: Option<usize>,
    /// τ: threshold on R_t (default 0.95).
    #[arg(long)]
    threshold: Option<f64>,
    /// Which side of τ is suspicious (default above).
    #[arg(long, value_enum)]
    direction: Option<Direction>,
    /// Write episode logs (JSONL, safetensors sidecars) into this folder.
    #[arg(long)]
    log_dir: Option<PathBuf>,
    /// Require `Authorization: Bearer KEY` on /v1/*.
    #[arg(long, env = "NAVHEADS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Inference jobs that may wait behind the running batch; more get 429.
    #[arg(long, default_value_t = ServeConfig::default().queue)]
    queue: usize,
    /// Most queued steps (of different episodes) run as one batch: one frame encode and one packed
    /// forward pass share each weight read, so more robots are served per second, but each step of
    /// a batch is answered when the whole batch is done. 1 runs one step at a time.
    #[arg(long, default_value_t = ServeConfig::default().max_batch)]
    max_batch: usize,
    /// How long the worker holding one step waits for others to join its batch, milliseconds (at
    /// most 1000). 0 batches only the steps already queued, so a lone robot never waits; more
    /// forms larger batches at light load at the price of that much latency per step.
    #[arg(long, default_value_t = ServeConfig::default().batch_wait.as_millis() as u64)]
    batch_wait_ms: u64,
    /// Live episodes held; more get 429.
    #[arg(long, default_value_t = ServeConfig::default().max_episodes)]
    max_episodes: usize,
    /// Frames one episode may hold; more get 422.
    #[arg(long, default_value_t = ServeConfig::default().max_frames)]
    max_frames: usize,
    /// Memory budget of all cached frame features, MiB; a full cache answers 429.
    #[arg(long, default_value_t = ServeConfig::default().cache_mib)]
    cache_mib: usize,
    /// Evict an episode idle this long, seconds.
    #[arg(long, default_value_t = ServeConfig::default().episode_ttl.as_secs())]
    episode_ttl_s: u64,
    /// Longest a request waits for the inference worker, milliseconds (then 503).
    #[arg(long, default_value_t = ServeConfig::default().deadline.as_millis() as u64)]
    deadline_ms: u64,
    /// Largest request body, MiB (then 413).
    #[arg(long, default_value_t = ServeConfig::default().body_limit >> 20)]
    body_limit_mib: usize,
    /// Largest image width and height, pixels, checked from the header before decoding (then 413).
    #[arg(long, default_value_t = ImageLimits::default().max_width)]
    max_image_side: u32,
    /// Keep every episode in Redis (redis://HOST:PORT[/DB]) as well as here, so that replicas
    /// behind a load balancer share them: a replica that gets a step of an episode it has not
    /// served loads it and encodes its frames again, and one replica's death loses no episode
    /// (docs/deployment.md). Redis unreachable: 503 `state_unavailable`. Without it, episodes live
    /// in this process only.
    #[arg(long, value_name = "URL")]
    state: Option<String>,
    /// With --state: how long a replica holds an episode for one request before another may take
    /// it, milliseconds; the longest a replica that died mid-step keeps its episodes waiting.
    #[arg(long, default_value_t = ServeConfig::default().lease.as_millis() as u64, requires = "state")]
    lease_ms: u64,
}

impl ServeArgs {
    fn detector(&self) -> anyhow::Result<Option<DetectorConfig>> {
        if let Some(path) = &self.detector {
            let cfg = DetectorConfig::from_json_file(path)
                .with_context(|| format!("reading --detector {}", path.display()))?;
            return Ok(Some(cfg));
        }
        if self.heads.is_none()
            && self.window.is_none()
            && self.patience.is_none()
            && self.threshold.is_none()
            && self.direction.is_none()
        {
            return Ok(None);
        }
        let paper = DetectorConfig::default();
        let heads = match &self.heads {
            Some(text) => parse_head_list(text).map_err(|e| anyhow::anyhow!("--heads: {e}"))?,
            None => paper.heads.clone(),
        };
        let cfg = DetectorConfig {
            heads,
            window: self.window.unwrap_or(paper.window),
            patience: self.patience.unwrap_or(paper.patience),
            threshold: self.threshold.unwrap_or(paper.threshold),
            direction: self.direction.unwrap_or_default(),
        };
        cfg.validate().context("detector flags")?;
        Ok(Some(cfg))
    }

    fn config(&self) -> anyhow::Result<ServeConfig> {
        let cfg = ServeConfig {
            bind: self.bind,
            model: self
                .model
                .clone()
                .map_or(ModelChoice::EmbeddedTiny, ModelChoice::Load),
            load: self.device.load_options()?,
            detector: self.detector()?,
            log_dir: self.log_dir.clone(),
            api_key: self.api_key.clone(),
            queue: self.queue,
            max_batch: self.max_batch,
            batch_wait: Duration::from_millis(self.batch_wait_ms),
            max_episodes: self.max_episodes,
            max_frames: self.max_frames,
            cache_mib: self.cache_mib,
            episode_ttl: Duration::from_secs(self.episode_ttl_s),
            deadline: Duration::from_millis(self.deadline_ms),
            body_limit: self.body_limit_mib.saturating_mul(1 << 20),
            image_limits: ImageLimits {
                max_width: self.max_image_side,
                max_height: self.max_image_side,
            },
            state: self.state.clone(),
            lease: Duration::from_millis(self.lease_ms),
            ..ServeConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let config = args.config()?;
    if !config.bind.ip().is_loopback() && config.api_key.is_none() {
        tracing::warn!(
            "listening on {} without --api-key: anyone who can reach it can drive the robot",
            config.bind
        );
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("building the runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .with_context(|| format!("binding {}", config.bind))?;
        navheads_server::serve(config, listener, shutdown_signal()).await?;
        Ok(())
    })
}

/// SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut term) => {
                term.recv().await;
            }
            Err(e) => {
                tracing::error!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = terminate => {}
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Serve {
        #[command(flatten)]
        args: ServeArgs,
    }

    fn parse(flags: &[&str]) -> anyhow::Result<ServeArgs> {
        Ok(Serve::try_parse_from(std::iter::once("serve").chain(flags.iter().copied()))?.args)
    }

    fn detector(flags: &[&str]) -> anyhow::Result<Option<DetectorConfig>> {
        parse(flags)?.detector()
    }

    #[test]
    fn batching_flags_reach_the_config_and_bad_values_name_the_flag() {
        let cfg = parse(&["--max-batch", "16", "--batch-wait-ms", "5"])
            .unwrap()
            .config()
            .unwrap();
        assert_eq!(
            (cfg.max_batch, cfg.batch_wait),
            (16, Duration::from_millis(5))
        );
        let defaults = parse(&[]).unwrap().config().unwrap();
        assert_eq!(
            (defaults.max_batch, defaults.batch_wait),
            (8, Duration::ZERO)
        );
        let err = parse(&["--batch-wait-ms", "2000"])
            .unwrap()
            .config()
            .unwrap_err();
        assert!(
            format!("{err:#}").contains("--batch-wait-ms 2000"),
            "{err:#}"
        );
        let err = parse(&["--max-batch", "0"]).unwrap().config().unwrap_err();
        assert!(format!("{err:#}").contains("--max-batch 0"), "{err:#}");
    }

    #[test]
    fn direction_is_the_contract_type_with_the_flag_spellings() {
        let below = detector(&["--direction", "below"]).unwrap().unwrap();
        assert_eq!(below.direction, Direction::Below);
        let above = detector(&["--direction", "above"]).unwrap().unwrap();
        assert_eq!(above.direction, Direction::Above);
        let unset = detector(&["--window", "4"]).unwrap().unwrap();
        assert_eq!((unset.direction, unset.window), (Direction::Above, 4));
        assert!(detector(&["--direction", "sideways"]).is_err());
        assert!(detector(&[]).unwrap().is_none());
    }
}
