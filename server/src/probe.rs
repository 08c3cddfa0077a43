//! `navheads probe`: one full VLA step on given frames, printed as JSON or a short report.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use navheads_heads::config::parse_head_list;
use navheads_model::{Decoding, ImageLimits, Navila, StepOptions, TinySpec, decode_image};

use crate::device_args::DeviceArgs;
use serde_json::json;

#[derive(Args)]
pub struct ProbeArgs {
    /// Checkpoint directory (VILA layout) or hub id such as a8cheng/navila-llama3-8b-8f.
    /// Without it the embedded tiny model runs (its answers are meaningless).
    #[arg(long)]
    model: Option<String>,
    /// The navigation instruction.
    #[arg(long)]
    instruction: String,
    /// Frames, oldest first, the current one last. NaVILA's rule picks 8 of them (black frames are
    /// added in front when there are fewer).
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// Heads to tap, as LAYER:HEAD pairs (0-based), e.g. 21:12,16:1,14:1.
    #[arg(long, value_parser = parse_head_list, default_value = "")]
    heads: std::vec::Vec<(usize, usize)>,
    /// Token budget for free decoding.
    #[arg(long, default_value_t = 32)]
    max_new_tokens: usize,
    /// `constrained` only produces NaVILA's ten answers; `free` is plain greedy decoding.
    #[arg(long, value_enum, default_value_t = Decoding::Constrained)]
    decoding: Decoding,
    #[command(flatten)]
    device: DeviceArgs,
    /// Print the whole result as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ProbeArgs) -> Result<()> {
    let load = args.device.load_options()?;
    let started = Instant::now();
    let model = match &args.model {
        Some(source) => Navila::load(source, &load).with_context(|| format!("loading {source}"))?,
        None => {
            eprintln!(
                "warning: no --model given: using the embedded tiny model, whose actions are meaningless"
            );
            Navila::tiny_with(&TinySpec::default(), &load)?
        }
    };
    let load_ms = ms(started);
    let started = Instant::now();
    let frames = args
        .images
        .iter()
        .map(|path| {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            let rgb = decode_image(&bytes, &ImageLimits::default())
                .with_context(|| format!("decoding {}", path.display()))?;
            Ok(model.encode_frame(&rgb)?)
        })
        .collect::<Result<Vec<_>>>()?;
    let vision_ms = ms(started);
    let opts = StepOptions {
        taps: args.heads.clone(),
        decoding: args.decoding,
        max_new_tokens: args.max_new_tokens,
        ..StepOptions::default()
    };
    let out = model.step(&args.instruction, &frames, &opts)?;
    let a = &out.attention;
    let values: Vec<Vec<Vec<f32>>> = (0..a.heads.len())
        .map(|h| {
            a.head(h)
                .chunks(a.tokens.max(1))
                .map(<[f32]>::to_vec)
                .collect()
        })
        .collect();
    let action = match &out.action {
        Ok(action) => serde_json::to_value(action)?,
        Err(e) => json!({"error": e.to_string()}),
    };
    if args.json {
        let doc = json!({
            "model": model.summary(),
            "prompt_token_ids": out.prompt_token_ids,
            "frame_indices": out.frame_indices,
            "frame_spans": out.frame_spans,
            "instruction_span": out.instruction_span,
            "generated_token_ids": out.generated_token_ids,
            "text": out.text,
            "action": action,
            "action_prob": out.action_prob,
            "attention": {"heads": a.heads, "frames": a.frames, "tokens": a.tokens, "values": values},
            "timing_ms": {
                "load": load_ms,
                "vision": vision_ms,
                "prefill": out.timing.prefill_ms,
                "decode": out.timing.decode_ms,
                "step": vision_ms + out.timing.prefill_ms + out.timing.decode_ms,
            },
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("answer:      {}", out.text);
        println!("action:      {action}");
        println!(
            "sequence:    {} tokens ({} frames, instruction tokens {}..{})",
            out.sequence_len,
            out.frame_spans.len(),
            out.instruction_span.0,
            out.instruction_span.1
        );
        println!(
            "timing (ms): load {load_ms:.1}, vision {vision_ms:.1} ({} frames), prefill {:.1}, decode {:.1}",
            frames.len(),
            out.timing.prefill_ms,
            out.timing.decode_ms
        );
        for (h, &(layer, head)) in a.heads.iter().enumerate() {
            let current: f32 = values[h]
                .last()
                .map_or(0.0, |row| row.iter().copied().fold(0.0, f32::max));
            println!("tap {layer}:{head}: current-frame peak attention {current:.4}");
        }
    }
    Ok(())
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Probe {
        #[command(flatten)]
        args: ProbeArgs,
    }

    fn decoding(flags: &[&str]) -> Result<Decoding, clap::Error> {
        let base = ["probe", "--instruction", "go", "--images", "a.png"];
        Probe::try_parse_from(base.iter().chain(flags)).map(|p| p.args.decoding)
    }

    #[test]
    fn decoding_is_the_contract_type_with_the_flag_spellings() {
        assert_eq!(decoding(&[]).unwrap(), Decoding::Constrained);
        assert_eq!(decoding(&["--decoding", "free"]).unwrap(), Decoding::Free);
        assert_eq!(
            decoding(&["--decoding", "constrained"]).unwrap(),
            Decoding::Constrained
        );
        assert!(decoding(&["--decoding", "greedy"]).is_err());
    }
}
