//! NaVILA's prompt: which frames a step sees, the exact prompt text in the llama_3 template, and its
//! tokenization by VILA's `tokenizer_image_token` rule, laid out in the expanded sequence the LLM runs
//! on (`docs/conventions.md#prompt-template`).

use std::ops::Range;
use std::path::Path;

use tokenizers::Tokenizer;

use crate::error::{ModelError, Result};

/// The sentinel that stands for one image in unexpanded prompt ids (VILA's `IMAGE_TOKEN_INDEX`).
pub const IMAGE_TOKEN_INDEX: i64 = -200;

const SYSTEM: &str = "<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\nYou are a helpful language and vision assistant. You are able to understand the visual content that the user provides, and assist the user with a variety of tasks using natural language.";
const USER: &str = "<|start_header_id|>user<|end_header_id|>\n\n";
const ASSISTANT: &str = "<|start_header_id|>assistant<|end_header_id|>\n\n";
const EOT: &str = "<|eot_id|>";

/// Which history frame feeds each of the `num_frames` slots (`None` = a black pad frame).
///
/// NaVILA pads with black frames in front until there are `num_frames`, then takes
/// `linspace(0, n−1, num_frames−1, endpoint=False)` floored, plus the current (last) frame.
pub fn select_frames(history_len: usize, num_frames: usize) -> Vec<Option<usize>> {
    let pad = num_frames.saturating_sub(history_len);
    let n = history_len + pad;
    let slot = |i: usize| i.checked_sub(pad);
    let history_slots = num_frames - 1;
    let step = (n - 1) as f64 / history_slots as f64;
    let mut picked: Vec<Option<usize>> = (0..history_slots)
        .map(|k| slot((k as f64 * step) as usize))
        .collect();
    picked.push(slot(n - 1));
    picked
}

/// The user message: `num_frames − 1` history placeholders, the current one, and the task.
fn question(instruction: &str, num_frames: usize) -> (String, String) {
    let head = format!(
        "Imagine you are a robot programmed for navigation tasks. You have been given a video of historical observations {}, and current observation <image>\n. Your assigned task is: \"",
        "<image>\n".repeat(num_frames - 1)
    );
    let tail = "\" Analyze this series of images to decide your next action, which could be turning left or right by a specific degree, moving forward a certain distance, or stop if the task is completed.";
    (head, format!("{instruction}{tail}"))
}

/// The full prompt string and the byte range of the instruction inside it.
pub fn prompt_text(instruction: &str, num_frames: usize) -> (String, Range<usize>) {
    let (head, rest) = question(instruction, num_frames);
    let before = format!("{SYSTEM}{EOT}{USER}{head}");
    let text = format!("{before}{rest}{EOT}{ASSISTANT}");
    (text, before.len()..before.len() + instruction.len())
}

/// Token ids and spans of one step's prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptLayout {
    pub text: String,
    /// Unexpanded ids with [`IMAGE_TOKEN_INDEX`] at each image.
    pub token_ids: Vec<i64>,
    /// Half-open span of each frame's tokens in the expanded sequence.
    pub frame_spans: Vec<Range<usize>>,
    /// Half-open span of the tokens overlapping the instruction text, in the expanded sequence.
    pub instruction_span: Range<usize>,
    /// Length of the expanded sequence.
    pub expanded_len: usize,
}

/// The checkpoint's tokenizer with the ids the prompt and decoding need.
pub struct PromptTokenizer {
    tokenizer: Tokenizer,
    bos: Option<u32>,
    stop_ids: Vec<u32>,
}

impl PromptTokenizer {
    /// `bos` is what HF's `tokenizer.bos_token_id` would be; `extra_stops` adds config eos ids.
    pub fn new(tokenizer: Tokenizer, bos: Option<u32>, extra_stops: &[u32]) -> Self {
        let mut stop_ids: Vec<u32> = ["<|end_of_text|>", EOT]
            .iter()
            .filter_map(|t| tokenizer.token_to_id(t))
            .chain(extra_stops.iter().copied())
            .collect();
        stop_ids.sort_unstable();
        stop_ids.dedup();
        Self {
            tokenizer,
            bos,
            stop_ids,
        }
    }

    /// Loads `tokenizer.json` and reads the BOS token from `tokenizer_config.json` /
    /// `special_tokens_map.json` beside it when present, else `<|begin_of_text|>`.
    pub fn from_dir(dir: &Path, config_bos: Option<u32>, extra_stops: &[u32]) -> Result<Self> {
        let path = dir.join("tokenizer.json");
        let tokenizer = Tokenizer::from_file(&path).map_err(|e| ModelError::Tokenizer {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let named_bos = ["tokenizer_config.json", "special_tokens_map.json"]
            .iter()
            .filter_map(|f| std::fs::read_to_string(dir.join(f)).ok())
            .filter_map(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
            .find_map(|v| {
                let bos = v.get("bos_token")?;
                bos.as_str()
                    .or_else(|| bos.get("content").and_then(|c| c.as_str()))
                    .map(str::to_string)
            });
        let bos = named_bos
            .and_then(|t| tokenizer.token_to_id(&t))
            .or(config_bos)
            .or_else(|| tokenizer.token_to_id("<|begin_of_text|>"));
        Ok(Self::new(tokenizer, bos, extra_stops))
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    pub fn stop_ids(&self) -> &[u32] {
        &self.stop_ids
    }

    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    fn encode(&self, text: &str, special: bool) -> Result<tokenizers::Encoding> {
        self.tokenizer
            .encode(text, special)
            .map_err(|e| ModelError::InvalidRequest(format!("tokenization failed: {e}")))
    }

    /// Ids of plain text (no special tokens added), e.g. an answer sentence.
    pub fn encode_plain(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self.encode(text, false)?.get_ids().to_vec())
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.tokenizer
            .decode(ids, true)
            .map_err(|e| ModelError::InvalidRequest(format!("detokenization failed: {e}")))
    }

    /// Builds the prompt of one step and lays it out with `tokens_per_frame` tokens per image.
    pub fn layout(
        &self,
        instruction: &str,
        num_frames: usize,
        tokens_per_frame: usize,
    ) -> Result<PromptLayout> {
        if instruction.trim().is_empty() {
            return Err(ModelError::InvalidRequest(
                "the instruction is empty".into(),
            ));
        }
        if instruction.contains("<image>") || instruction.contains("<|") {
            return Err(ModelError::InvalidRequest(
                "the instruction may not contain `<image>` or special-token markup `<|…|>`".into(),
            ));
        }
        let (text, instruction_bytes) = prompt_text(instruction, num_frames);
        let chunks: Vec<&str> = text.split("<image>").collect();
        let encodings = chunks
            .iter()
            .map(|c| self.encode(c, true))
            .collect::<Result<Vec<_>>>()?;
        // tokenizer_image_token: when chunk 0 starts with BOS, emit that BOS once and drop the first
        // token of every chunk (chunk 0 included); otherwise keep every chunk whole.
        let offset =
            usize::from(self.bos.is_some() && encodings[0].get_ids().first().copied() == self.bos);
        let last_chunk_start = text.len() - chunks[chunks.len() - 1].len();
        let mut token_ids: Vec<i64> = Vec::new();
        if offset == 1 {
            token_ids.push(i64::from(encodings[0].get_ids()[0]));
        }
        let mut instruction_unexpanded: Option<Range<usize>> = None;
        for (c, enc) in encodings.iter().enumerate() {
            if c > 0 {
                token_ids.push(IMAGE_TOKEN_INDEX);
            }
            let is_last = c == encodings.len() - 1;
            for (t, (&id, &(start, end))) in enc.get_ids().iter().zip(enc.get_offsets()).enumerate()
            {
                if t < offset {
                    continue;
                }
                if is_last && enc.get_special_tokens_mask()[t] == 0 {
                    let (s, e) = (start + last_chunk_start, end + last_chunk_start);
                    if s < instruction_bytes.end && e > instruction_bytes.start {
                        let idx = token_ids.len();
                        let span = instruction_unexpanded.get_or_insert(idx..idx);
                        span.end = idx + 1;
                    }
                }
                token_ids.push(i64::from(id));
            }
        }
        let instruction_unexpanded = instruction_unexpanded.ok_or_else(|| {
            ModelError::InvalidRequest("the instruction produced no tokens".into())
        })?;
        let extra = tokens_per_frame - 1;
        let mut frame_spans = Vec::with_capacity(num_frames);
        for (i, &id) in token_ids.iter().enumerate() {
            if id == IMAGE_TOKEN_INDEX {
                let start = i + frame_spans.len() * extra;
                frame_spans.push(start..start + tokens_per_frame);
            }
        }
        let shift = frame_spans.len() * extra;
        Ok(PromptLayout {
            text,
            expanded_len: token_ids.len() + shift,
            instruction_span: instruction_unexpanded.start + shift
                ..instruction_unexpanded.end + shift,
            frame_spans,
            token_ids,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_rule_pads_in_front_and_samples_like_numpy() {
        assert_eq!(
            select_frames(3, 8),
            vec![None, None, None, None, None, Some(0), Some(1), Some(2)]
        );
        assert_eq!(select_frames(8, 8), (0..8).map(Some).collect::<Vec<_>>());
        // n = 20: floor(k * 19 / 7) = 0 2 5 8 10 13 16, then 19.
        assert_eq!(
            select_frames(20, 8),
            [0, 2, 5, 8, 10, 13, 16, 19].map(Some).to_vec()
        );
        assert_eq!(select_frames(1, 8).last(), Some(&Some(0)));
    }

    #[test]
    fn prompt_has_navila_placeholders_and_template() {
        let (text, span) = prompt_text("Go to the kitchen.", 8);
        assert_eq!(text.matches("<image>").count(), 8);
        assert_eq!(&text[span], "Go to the kitchen.");
        assert!(
            text.starts_with("<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\n")
        );
        assert!(text.ends_with("<|eot_id|><|start_header_id|>assistant<|end_header_id|>\n\n"));
        assert!(text.contains("observations <image>\n<image>\n<image>\n<image>\n<image>\n<image>\n<image>\n, and current observation <image>\n. Your assigned task is: \"Go to the kitchen.\" Analyze"));
    }
}
