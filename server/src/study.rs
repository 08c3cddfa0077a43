//! `navheads study …`: the offline study that finds a model's navigation heads and detector
//! settings from episode logs. A thin layer over `navheads_study::study`; every stage reads logs in
//! our JSONL or the paper's (`--format`, detected per file when omitted) and writes one file.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use navheads_heads::DetectorConfig;
use navheads_heads::config::DetectorConfigFile;
use navheads_heads::log::{LogFormat, LogItem, ReadOptions, read_logs};
use navheads_study::labels::{LabelerConfig, Labels, write_label_rows};
use navheads_study::r2r::R2rIndex;
use navheads_study::select::{HeadRanking, HtmpRanking};
use navheads_study::study;
use navheads_study::sweep::SweepGrid;

/// The study stages, in pipeline order: label → htmp (optional) → select → sweep → compare → report.
#[derive(Subcommand)]
pub enum StudyCommand {
    /// Stage 1: label every logged step normal (0), anomaly (1) or unlabelled (−1) against the R2R
    /// reference path (target tracking, Δd, one-way state machine with patience; paper §3.2).
    /// Writes JSONL rows {episode_id, step, gt_label, category, target_wp, dist_to_target, …}.
    Label(LabelArgs),
    /// Stage 2 (optional): rank heads by the spatio-temporal alignment score I_diag over episodes
    /// with SPL = 1 (Eq. 1–3). Needs logs with matrices. The top 10 % are the H_tmp candidates.
    Htmp(HtmpArgs),
    /// Stage 3: rank heads by Cohen's d of the current-frame s_peak between labelled normal and
    /// anomaly steps (Eq. 4), keep the top 20 and choose K by the elbow rule. Writes
    /// {"ranking": [{"head": "l,h", "d": …}], "k": K}.
    Select(SelectArgs),
    /// Stage 4: grid-search K, W, P ∈ 1..10 and 9 thresholds τ (9,000 settings) on episode-level
    /// EDR/FER; pick max Gap with 5 % ≤ FER ≤ 10 %. Writes best_config.json, which
    /// `navheads serve --detector` accepts as its detector config.
    Sweep(SweepArgs),
    /// Stage 5: compare the detector with the stagnation, action-failure and action-probability
    /// baselines, Table-2 style (episode-level EDR/FER/Gap, step-level P/R/F1 on N→A episodes).
    Compare(CompareArgs),
    /// Stage 6: PNG figures (Cohen's d per head, EDR/FER/Gap against K, W, P and τ, one episode's
    /// R_t trace with its GT phases and the alarm) and a Markdown summary.
    Report(ReportArgs),
    /// One episode log (our JSONL) as an MCAP recording: poses, actions, R_t/E_t, anomalies and
    /// rollbacks on Foxglove-readable schemas (record/README.md). The log has no clock: its
    /// records are laid out --step-s apart from the Unix epoch.
    #[command(name = "export-mcap")]
    ExportMcap(ExportMcapArgs),
}

#[derive(Args)]
pub struct ExportMcapArgs {
    /// The episode's log file (`<episode_id>.jsonl` in the server's --log-dir).
    #[arg(long)]
    log: PathBuf,
    /// The MCAP file to write (created or truncated).
    #[arg(long)]
    out: PathBuf,
    /// Seconds between two consecutive records in the recording.
    #[arg(long, default_value_t = 1.0)]
    step_s: f64,
}

/// Log formats on the command line.
#[derive(Clone, Copy, ValueEnum)]
enum Format {
    /// Our episode log (header / step / summary records).
    Navheads,
    /// The paper's JSONL (episode_id, step, action_name, agent_x/y/z, metrics_per_head).
    Hivla,
}

#[derive(Args)]
struct LogArgs {
    /// Episode log files or folders (every *.jsonl / *.jsonl.gz inside).
    #[arg(long, required = true, num_args = 1..)]
    logs: Vec<PathBuf>,
    /// Log format; detected from each file's first record when omitted.
    #[arg(long, value_enum)]
    format: Option<Format>,
}

impl LogArgs {
    /// Streams the logs, ticking a spinner per episode.
    fn read(&self, opts: ReadOptions, what: &str) -> Result<impl Iterator<Item = LogItem>> {
        let format = self.format.map(|f| match f {
            Format::Navheads => LogFormat::Navheads,
            Format::Hivla => LogFormat::Hivla,
        });
        let iter = read_logs(&self.logs, format, opts).context("opening the logs")?;
        let bar = ProgressBar::new_spinner();
        bar.set_style(
            ProgressStyle::with_template("{spinner} {msg}: {pos} episodes ({elapsed})")
                .expect("static template"),
        );
        bar.set_message(what.to_string());
        bar.enable_steady_tick(Duration::from_millis(120));
        Ok(iter.inspect(move |item: &LogItem| {
            bar.inc(1);
            if item.is_err() {
                bar.abandon();
            }
        }))
    }
}

#[derive(Args)]
pub struct LabelArgs {
    /// R2R episode files (`{split}.json[.gz]`) holding the episodes' reference paths.
    #[arg(long, required = true, num_args = 1..)]
    episodes: Vec<PathBuf>,
    #[command(flatten)]
    logs: LogArgs,
    /// P_gt: consecutive deviated (or, in an anomaly, on-track) steps that switch phase.
    #[arg(long, default_value_t = navheads_study::labels::LABEL_PATIENCE)]
    patience: usize,
    /// Δd above this (metres) counts as a deviation.
    #[arg(long, default_value_t = navheads_study::labels::DIST_DELTA_THRESHOLD_M)]
    dist_delta_threshold: f64,
    /// Output JSONL.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct HtmpArgs {
    #[command(flatten)]
    logs: LogArgs,
    /// Share of ranked heads kept as candidates.
    #[arg(long, default_value_t = navheads_study::select::HTMP_TOP_RATIO)]
    top_ratio: f64,
    /// Output JSON {ranking: [{head, score, steps}], episodes, top_k}.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct SelectArgs {
    #[command(flatten)]
    logs: LogArgs,
    /// labels.jsonl from `study label`.
    #[arg(long)]
    labels: PathBuf,
    /// htmp.json from `study htmp`: only its top candidates are ranked.
    #[arg(long)]
    candidates: Option<PathBuf>,
    /// How many heads the ranking keeps.
    #[arg(long, default_value_t = navheads_study::select::TOP_HEADS)]
    top: usize,
    /// The shuffled-label control: rank on the labels permuted among the labelled steps with
    /// this seed (the same numbers of normal and anomaly steps), so d shows what selection finds
    /// by chance.
    #[arg(long, value_name = "SEED")]
    shuffle_labels: Option<u64>,
    /// With --shuffle-labels: permute only among steps of the same index (in different
    /// episodes), the control for attention that drifts with the step while anomalies come late.
    #[arg(long, requires = "shuffle_labels")]
    within_step: bool,
    /// Output JSON.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct SweepArgs {
    #[command(flatten)]
    logs: LogArgs,
    /// labels.jsonl from `study label`.
    #[arg(long)]
    labels: PathBuf,
    /// heads.json from `study select` (its ranking is the head order for K).
    #[arg(long)]
    heads: PathBuf,
    /// Output best_config.json.
    #[arg(long)]
    out: PathBuf,
    /// Also write every evaluated setting as CSV.
    #[arg(long)]
    table: Option<PathBuf>,
}

#[derive(Args)]
pub struct CompareArgs {
    #[command(flatten)]
    logs: LogArgs,
    /// labels.jsonl from `study label`.
    #[arg(long)]
    labels: PathBuf,
    /// Detector config: best_config.json from `study sweep`, or the wire form {heads, window, …}.
    #[arg(long)]
    config: PathBuf,
    /// Write the Markdown table here (it is always printed).
    #[arg(long)]
    out_md: Option<PathBuf>,
    /// Write the full comparison (all categories, both step scorings) as JSON.
    #[arg(long)]
    out_json: Option<PathBuf>,
}

#[derive(Args)]
pub struct ReportArgs {
    #[command(flatten)]
    logs: LogArgs,
    /// labels.jsonl from `study label`.
    #[arg(long)]
    labels: PathBuf,
    /// heads.json from `study select`.
    #[arg(long)]
    heads: PathBuf,
    /// best_config.json from `study sweep` (its heads must be the ranking's first K).
    #[arg(long)]
    config: PathBuf,
    /// Episode whose R_t trace is drawn (default: the first N→A episode the detector catches).
    #[arg(long)]
    episode: Option<String>,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

/// Runs one study stage.
pub fn run(cmd: StudyCommand) -> Result<()> {
    match cmd {
        StudyCommand::Label(a) => label(a),
        StudyCommand::Htmp(a) => htmp(a),
        StudyCommand::Select(a) => select(a),
        StudyCommand::Sweep(a) => sweep(a),
        StudyCommand::Compare(a) => compare(a),
        StudyCommand::Report(a) => report(a),
        StudyCommand::ExportMcap(a) => {
            let done = crate::export_mcap::export(&a.log, &a.out, a.step_s)?;
            let counts: Vec<String> = done
                .counts
                .iter()
                .map(|(topic, n)| format!("{} {n}", topic.name()))
                .collect();
            println!(
                "wrote {} (episode {}): {}",
                a.out.display(),
                done.episode_id,
                counts.join(", ")
            );
            Ok(())
        }
    }
}

fn label(a: LabelArgs) -> Result<()> {
    let r2r = R2rIndex::read(&a.episodes).context("reading the R2R episodes")?;
    let cfg = LabelerConfig {
        patience: a.patience,
        dist_delta_threshold: a.dist_delta_threshold,
    };
    let out = study::label(
        &r2r,
        a.logs.read(
            ReadOptions {
                heads: Some(BTreeSet::new()),
                matrices: false,
            },
            "labelling",
        )?,
        &cfg,
    )?;
    write_label_rows(&a.out, &out.rows)?;
    let c = out.counts;
    println!(
        "episodes: {} only normal, {} only anomaly, {} normal→anomaly; steps: {} normal, {} anomaly, {} unlabelled",
        c.only_normal,
        c.only_anomaly,
        c.normal_to_anomaly,
        c.normal_steps,
        c.anomaly_steps,
        c.unlabelled_steps
    );
    if !out.missing.is_empty() {
        eprintln!(
            "warning: {} logged episodes have no reference path and were skipped",
            out.missing.len()
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

fn htmp(a: HtmpArgs) -> Result<()> {
    let ranking = study::htmp(
        a.logs.read(
            ReadOptions {
                heads: None,
                matrices: true,
            },
            "scoring I_diag",
        )?,
        a.top_ratio,
    )?;
    write_json(&a.out, &ranking)?;
    println!(
        "{} heads ranked over {} SPL = 1 episodes; top {} are candidates",
        ranking.ranking.len(),
        ranking.episodes,
        ranking.top_k
    );
    for e in ranking.ranking.iter().take(10) {
        println!(
            "  {:>6}  I_diag {:.4}",
            navheads_heads::config::head_key(e.head),
            e.score
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

fn select(a: SelectArgs) -> Result<()> {
    let mut labels = Labels::read(&a.labels)?;
    if let Some(seed) = a.shuffle_labels {
        labels = if a.within_step {
            labels.shuffled_within_step(seed)
        } else {
            labels.shuffled(seed)
        };
        println!(
            "labels permuted among the labelled steps{} (seed {seed}): a chance control",
            if a.within_step {
                " of each step index"
            } else {
                ""
            }
        );
    }
    let candidates: Option<BTreeSet<_>> = match &a.candidates {
        Some(p) => Some(
            read_json::<HtmpRanking>(p)?
                .candidates()
                .into_iter()
                .collect(),
        ),
        None => None,
    };
    let opts = ReadOptions {
        heads: candidates.clone(),
        matrices: false,
    };
    let ranking = study::select(
        a.logs.read(opts, "collecting s_peak")?,
        &labels,
        candidates.as_ref(),
        a.top,
    )?;
    write_json(&a.out, &ranking)?;
    for (i, h) in ranking.ranking.iter().enumerate() {
        println!(
            "  #{:<2} {:>6}  d = {:.4}  (normal {}, anomaly {})",
            i + 1,
            navheads_heads::config::head_key(h.head),
            h.d,
            h.n_normal,
            h.n_anomaly
        );
    }
    println!("elbow K = {}; wrote {}", ranking.k, a.out.display());
    Ok(())
}

fn study_set(
    logs: &LogArgs,
    labels: &Labels,
    heads: &[navheads_heads::HeadId],
) -> Result<navheads_study::dataset::StudySet> {
    let opts = ReadOptions {
        heads: Some(heads.iter().copied().collect()),
        matrices: false,
    };
    Ok(study::study_set(
        logs.read(opts, "joining logs and labels")?,
        labels,
        heads,
    )?)
}

fn sweep(a: SweepArgs) -> Result<()> {
    let labels = Labels::read(&a.labels)?;
    let ranking: HeadRanking = read_json(&a.heads)?;
    let set = study_set(&a.logs, &labels, &ranking.head_order())?;
    let grid = SweepGrid::default();
    let pairs = (grid.windows.len() * grid.ks.len().min(set.heads.len())) as u64;
    let bar = ProgressBar::new(pairs);
    bar.set_style(
        ProgressStyle::with_template("sweep {bar:40} {pos}/{len} (W, K) pairs ({elapsed})")
            .expect("static template"),
    );
    let result = study::sweep(&set, &grid, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    let b = &result.best;
    write_json(&a.out, b)?;
    if let Some(t) = &a.table {
        result.write_csv(t)?;
    }
    println!(
        "{} settings over {} episodes ({} labelled steps); best ({:?}): K={} W={} P={} tau={} {} → EDR {:.3} FER {:.3} Gap {:.3}, step P/R/F1 {:.3}/{:.3}/{:.3}",
        result.rows.len(),
        set.episodes.len(),
        set.steps(),
        b.selection,
        b.k,
        b.w,
        b.p,
        b.tau,
        b.direction.symbol(),
        b.edr,
        b.fer,
        b.gap,
        b.precision,
        b.recall,
        b.f1
    );
    println!("wrote {}", a.out.display());
    Ok(())
}

fn compare(a: CompareArgs) -> Result<()> {
    let labels = Labels::read(&a.labels)?;
    let config = DetectorConfig::from_json_file(&a.config)?;
    let set = study_set(&a.logs, &labels, &config.heads)?;
    let cmp = study::compare(&set, &config)?;
    let md = cmp.to_markdown();
    print!("{md}");
    if let Some(p) = &a.out_md {
        std::fs::write(p, &md).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.out_json {
        write_json(p, &cmp)?;
    }
    Ok(())
}

fn report(a: ReportArgs) -> Result<()> {
    let labels = Labels::read(&a.labels)?;
    let ranking: HeadRanking = read_json(&a.heads)?;
    let config = DetectorConfig::from_json_file(&a.config)?;
    let set = study_set(&a.logs, &labels, &ranking.head_order())?;
    if set.heads.get(..config.heads.len()) != Some(&config.heads[..]) {
        bail!(
            "{}: its heads are not the first K heads of {}",
            a.config.display(),
            a.heads.display()
        );
    }
    let files = study::report(&set, &ranking, &config, a.episode.as_deref(), &a.out)?;
    for f in &files.figures {
        println!("wrote {}", f.display());
    }
    println!("wrote {}", files.summary.display());
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}
