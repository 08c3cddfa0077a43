//! LLaMA-3 decoder: GQA attention with RoPE (θ and llama3 frequency scaling from the config), RMSNorm,
//! SwiGLU, untied `lm_head`, a preallocated KV cache and prefill over input embeddings.
//!
//! Attention is computed eagerly in f32 (as HF's eager path does) so the softmax probabilities exist;
//! when taps are requested the tapped heads' rows are reduced to frame×token matrices right there,
//! from the same probabilities that produce the layer's output (see [`crate::taps`]).

use std::ops::Range;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::kv_cache::KvCache;
use rayon::prelude::*;

use crate::attention::{CpuAttention, TapRequest};
use crate::linear::{Linear, with_f32};
use crate::norm::Norm;

use crate::checkpoint::Weights;
use crate::config::{LlamaConfig, Rope};
use crate::error::{ModelError, Result};
use crate::taps::TapPlan;

/// The dimensions the decoder runs with (vocabulary from the embedding's shape).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LlamaDims {
    pub hidden: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub vocab: usize,
    pub rms_norm_eps: f64,
    pub rope: Rope,
}

struct Attention {
    /// Q, K and V side by side: `[(heads + 2 · kv_heads) · head_dim, hidden]`.
    qkv_proj: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn load(w: &Weights, d: &LlamaDims) -> Result<Self> {
        let (q_out, kv_out) = (d.heads * d.head_dim, d.kv_heads * d.head_dim);
        let part = |name: &str, out: usize| w.pp(name).block_linear(d.hidden, out);
        let qkv = Linear::concat(&[
            part("q_proj", q_out)?,
            part("k_proj", kv_out)?,
            part("v_proj", kv_out)?,
        ])?;
        Ok(Self {
            qkv_proj: w.finish(qkv, "{q,k,v}_proj")?,
            o_proj: w.finish(w.pp("o_proj").block_linear(q_out, d.hidden)?, "o_proj")?,
            heads: d.heads,
            kv_heads: d.kv_heads,
            head_dim: d.head_dim,
        })
    }

    /// `x`: the rows of several sequences packed one after another, `[1, ΣL, hidden]`, sequence
    /// `s` at positions `pos_s..pos_s+L_s` of its own cache; all of them enter their cache. No row
    /// attends another sequence's keys. Per sequence, the rows `attend..L` are attended (the taps
    /// come from them), and for the rows `output..L` only (`attend ≤ output`) the result holds
    /// `residual` plus the layer output, packed in the same order; beside it, each sequence's tapped
    /// heads of this layer as `[frames, tokens]` pieces.
    fn forward(
        &self,
        x: &Tensor,
        residual: &Tensor,
        segments: &mut [AttentionSegment<'_>],
    ) -> Result<(Tensor, Vec<LayerTaps>)> {
        let (_, total, _) = x.dims3()?;
        let (hq, hkv, hd) = (self.heads, self.kv_heads, self.head_dim);
        let width = (hq + 2 * hkv) * hd;
        // Token-major `[1, ΣL, heads, head_dim]` views of one product: what the caches store.
        let qkv = match self.qkv_proj.cpu_product(x, None)? {
            Some((mut values, _)) => {
                // Q and K rotated where the product wrote them, each sequence at its own positions.
                let mut rest = values.as_mut_slice();
                for seg in segments.iter() {
                    let (mine, tail) = rest.split_at_mut(seg.rows * width);
                    with_f32(seg.cos, |cos| {
                        with_f32(seg.sin, |sin| {
                            rotate_in_place(mine, width, hq + hkv, cos, sin);
                            Ok(())
                        })
                    })?;
                    rest = tail;
                }
                Tensor::from_vec(values, (1, total, hq + 2 * hkv, hd), x.device())?
            }
            None => {
                let qkv = self
                    .qkv_proj
                    .forward(x)?
                    .reshape((1, total, hq + 2 * hkv, hd))?;
                let mut rotated = Vec::with_capacity(segments.len());
                let mut offset = 0;
                for seg in segments.iter() {
                    let part = qkv.narrow(1, offset, seg.rows)?;
                    let rotate = |t: Tensor| {
                        candle_nn::rotary_emb::rope_thd(&t.contiguous()?, seg.cos, seg.sin)
                    };
                    rotated.push(Tensor::cat(
                        &[
                            rotate(part.narrow(2, 0, hq)?)?,
                            rotate(part.narrow(2, hq, hkv)?)?,
                            part.narrow(2, hq + hkv, hkv)?,
                        ],
                        2,
                    )?);
                    offset += seg.rows;
                }
                Tensor::cat(&rotated, 1)?
            }
        };
        let scale = 1.0 / (hd as f64).sqrt();
        let mut outputs = Vec::with_capacity(segments.len());
        let mut residuals = Vec::with_capacity(segments.len());
        let mut tapped = Vec::with_capacity(segments.len());
        let mut offset = 0;
        for seg in segments.iter_mut() {
            let (l, (attend, output)) = (seg.rows, seg.rows_used);
            let qkv = qkv.narrow(1, offset, l)?;
            let q = qkv.narrow(2, 0, hq)?.narrow(1, attend, l - attend)?;
            let k = qkv.narrow(2, hq, hkv)?.contiguous()?;
            let v = qkv.narrow(2, hq + hkv, hkv)?.contiguous()?;
            let (k, v) = seg.cache.append(&k, &v)?;
            // Position of the first query row attended.
            let pos = k.dim(1)? - l + attend;
            residuals.push(residual.narrow(1, offset + output, l - output)?);
            let (out, taps) = if x.device().is_cpu() {
                let f32 = |t: &Tensor| t.to_dtype(DType::F32);
                let wanted = seg
                    .taps
                    .map(|(plan, layer)| (plan, plan.heads_in(layer)))
                    .filter(|(_, heads)| !heads.is_empty());
                let request = wanted.map(|(plan, heads)| TapRequest {
                    heads,
                    query: plan.query().clone(),
                    frames: plan.frame_spans(),
                });
                let (out, pieces, spent) = CpuAttention::new(scale as f32, Some(pos), request)
                    .untapped_from(output - attend)
                    .run(&f32(&q)?, &f32(&k)?, &f32(&v)?)?;
                let taps = match wanted {
                    Some((plan, _)) => plan.take_pieces(pieces, spent)?,
                    None => Vec::new(),
                };
                (out, taps)
            } else {
                self.eager(&q, &k, &v, pos, scale, seg.taps)?
            };
            outputs.push(
                out.narrow(1, output - attend, l - output)?
                    .to_dtype(x.dtype())?,
            );
            tapped.push(taps);
            offset += l;
        }
        Ok((
            self.o_proj
                .forward_residual(&Tensor::cat(&outputs, 1)?, &Tensor::cat(&residuals, 1)?)?,
            tapped,
        ))
    }

    /// HF's eager attention in candle ops (any device): heads-first copies, scores for a chunk of
    /// query rows at a time with an additive causal mask, softmax, the taps from those
    /// probabilities, P·V. Returns `[1, L, heads · head_dim]` in f32.
    fn eager(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        pos: usize,
        scale: f64,
        taps: Option<(&TapPlan, usize)>,
    ) -> Result<(Tensor, Vec<(usize, Tensor)>)> {
        let (hq, hkv, hd) = (self.heads, self.kv_heads, self.head_dim);
        let l = q.dim(1)?;
        let heads_first = |t: &Tensor| -> Result<Tensor> {
            Ok(t.transpose(1, 2)?.to_dtype(DType::F32)?.contiguous()?)
        };
        let (q, k32, v32) = (heads_first(q)?, heads_first(k)?, heads_first(v)?);
        // GQA without copying K/V: query head h = g·n_rep + r reads kv head g, so grouping the query
        // heads by kv head turns the product into one batched matmul per kv head.
        let n_rep = hq / hkv;
        let mut outputs = Vec::new();
        let mut tapped = Vec::new();
        for chunk in query_chunks(l, pos, q.device())? {
            let (start, c) = (chunk.rows.start, chunk.rows.len());
            // Causality: this chunk's queries see keys up to its last position only.
            let keys = pos + chunk.rows.end;
            let qc = q
                .narrow(2, start, c)?
                .contiguous()?
                .reshape((1, hkv, n_rep * c, hd))?;
            let kc = k32.narrow(2, 0, keys)?;
            let scores = (qc.matmul(&kc.t()?)? * scale)?.reshape((1, hq, c, keys))?;
            let scores = match &chunk.mask {
                Some(mask) => scores.broadcast_add(mask)?,
                None => scores,
            };
            let probs = crate::fast::softmax_last_dim(&scores)?;
            if let Some((plan, layer)) = taps {
                // The tapped rows this chunk holds (the span may straddle chunks).
                let q = plan.query();
                let (lo, hi) = (q.start.max(pos + start), q.end.min(pos + chunk.rows.end));
                if lo < hi {
                    let rows = probs.narrow(2, lo - pos - start, hi - lo)?;
                    tapped.extend(plan.reduce_layer(layer, &rows, lo - q.start..hi - q.start)?);
                }
            }
            outputs.push(
                probs
                    .reshape((1, hkv, n_rep * c, keys))?
                    .matmul(&v32.narrow(2, 0, keys)?)?
                    .reshape((1, hq, c, hd))?,
            );
        }
        let out = Tensor::cat(&outputs, 2)?
            .transpose(1, 2)?
            .reshape((1, l, hq * hd))?;
        Ok((out, tapped))
    }
}

/// Queries attended together, with the additive causal mask of their keys (none for one token).
struct QueryChunk {
    rows: Range<usize>,
    mask: Option<Tensor>,
}

/// Query rows per attention chunk: bounds the score buffer to `CHUNK × keys` instead of `L × L` and
/// lets early chunks skip the keys they cannot see (about half the work of a causal prefill). The
/// schedule does not depend on taps, so a tapped pass computes exactly what an untapped one does.
const CHUNK: usize = 512;

fn query_chunks(l: usize, pos: usize, device: &Device) -> Result<Vec<QueryChunk>> {
    let bounds: Vec<usize> = (0..l).step_by(CHUNK).chain([l]).collect();
    bounds
        .windows(2)
        .map(|w| {
            let rows = w[0]..w[1];
            let mask = if l > 1 {
                Some(causal_mask(rows.clone(), pos, device)?)
            } else {
                None
            };
            Ok(QueryChunk { rows, mask })
        })
        .collect()
}

struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

impl Mlp {
    /// `residual + mlp(x)`.
    fn forward(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        let h = self.gate_proj.forward_swiglu(&self.up_proj, x)?;
        Ok(self.down_proj.forward_residual(&h, residual)?)
    }
}

struct Block {
    input_layernorm: Norm,
    self_attn: Attention,
    post_attention_layernorm: Norm,
    mlp: Mlp,
}

impl Block {
    fn load(w: &Weights, d: &LlamaDims) -> Result<Self> {
        let norm = |name: &str| -> Result<Norm> {
            Ok(Norm::rms_norm(
                w.pp(name).get(d.hidden, "weight")?,
                d.rms_norm_eps,
            ))
        };
        let mw = w.pp("mlp");
        let linear = |name: &str, i: usize, o: usize| -> Result<Linear> {
            mw.finish(mw.pp(name).block_linear(i, o)?, name)
        };
        Ok(Self {
            input_layernorm: norm("input_layernorm")?,
            self_attn: Attention::load(&w.pp("self_attn"), d)?,
            post_attention_layernorm: norm("post_attention_layernorm")?,
            mlp: Mlp {
                gate_proj: linear("gate_proj", d.hidden, d.intermediate)?,
                up_proj: linear("up_proj", d.hidden, d.intermediate)?,
                down_proj: linear("down_proj", d.intermediate, d.hidden)?,
            },
        })
    }
}

/// One sequence's tapped pieces of a layer: (position in the request, `[frames, tokens]` piece).
type LayerTaps = Vec<(usize, Tensor)>;

/// One sequence's share of a packed attention pass.
struct AttentionSegment<'a> {
    /// Its rows in the packed input.
    rows: usize,
    /// RoPE tables of those rows' positions.
    cos: &'a Tensor,
    sin: &'a Tensor,
    cache: &'a mut KvCache,
    taps: Option<(&'a TapPlan, usize)>,
    /// (attend, output): the first row attended and the first row whose output is returned.
    rows_used: (usize, usize),
}

/// One sequence of [`Llama::forward_batch`]: `[1, L, hidden]` input embeddings, its state, its taps
/// and how many final positions to return.
pub struct Pass<'a> {
    pub x: Tensor,
    pub state: &'a mut DecodeState,
    pub taps: Option<&'a TapPlan>,
    pub keep: usize,
}

/// Per-sequence state: one preallocated K/V buffer per layer and the position reached.
pub struct DecodeState {
    caches: Vec<KvCache>,
    cos: Tensor,
    sin: Tensor,
    pos: usize,
    capacity: usize,
}

pub struct Llama {
    embed_tokens: Tensor,
    layers: Vec<Block>,
    norm: Norm,
    lm_head: Linear,
    dims: LlamaDims,
    dtype: DType,
}

impl Llama {
    /// `w` is rooted at the LLM's safetensors (HF `LlamaForCausalLM` names).
    pub(crate) fn load(w: &Weights, cfg: &LlamaConfig, rope: Rope) -> Result<Self> {
        let hidden = cfg.hidden_size;
        let embed_name = "model.embed_tokens.weight";
        let embed_tokens = w.get_any(embed_name, &[cfg.vocab_size.unwrap_or(0), hidden])?;
        let (vocab, embed_hidden) = embed_tokens.dims2().map_err(|_| {
            w.shape_error(embed_name, vec![0, hidden], embed_tokens.dims().to_vec())
        })?;
        if embed_hidden != hidden {
            return Err(w.shape_error(embed_name, vec![vocab, hidden], vec![vocab, embed_hidden]));
        }
        let dims = LlamaDims {
            hidden,
            intermediate: cfg.intermediate_size,
            layers: cfg.num_hidden_layers,
            heads: cfg.num_attention_heads,
            kv_heads: cfg.num_kv_heads(),
            head_dim: cfg.head_dim(),
            vocab,
            rms_norm_eps: cfg.rms_norm_eps,
            rope,
        };
        let layers = (0..dims.layers)
            .map(|i| Block::load(&w.pp(format!("model.layers.{i}")), &dims))
            .collect::<Result<_>>()?;
        let norm = Norm::rms_norm(w.pp("model.norm").get(hidden, "weight")?, cfg.rms_norm_eps);
        let lm_head = if cfg.tie_word_embeddings {
            Linear::new(embed_tokens.clone(), None)
        } else {
            w.pp("lm_head").linear(hidden, vocab, false)?
        };
        Ok(Self {
            embed_tokens,
            layers,
            norm,
            lm_head,
            dims,
            dtype: w.compute_dtype(),
        })
    }

    pub fn dims(&self) -> &LlamaDims {
        &self.dims
    }

    pub fn device(&self) -> &Device {
        self.embed_tokens.device()
    }

    /// `[n, hidden]` embeddings of token ids.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        if let Some(bad) = ids.iter().find(|&&id| id as usize >= self.dims.vocab) {
            return Err(ModelError::InvalidRequest(format!(
                "token id {bad} is outside the vocabulary of {}",
                self.dims.vocab
            )));
        }
        let ids = Tensor::new(ids, self.device())?;
        Ok(self
            .embed_tokens
            .index_select(&ids, 0)?
            .to_dtype(self.dtype)?)
    }

    /// A fresh state able to hold `capacity` positions without reallocating.
    pub fn new_state(&self, capacity: usize) -> Result<DecodeState> {
        let (cos, sin) = rope_tables(&self.dims, capacity, self.device())?;
        Ok(DecodeState {
            caches: (0..self.dims.layers)
                .map(|_| KvCache::new(1, capacity))
                .collect(),
            cos: cos.to_dtype(self.dtype)?,
            sin: sin.to_dtype(self.dtype)?,
            pos: 0,
            capacity,
        })
    }

    /// Runs `[1, L, hidden]` embeddings through the decoder from the state's position and returns the
    /// final-normed hidden states of the last `keep` positions `[1, keep, hidden]` (1 ≤ keep ≤ L)
    /// plus the tapped matrices (in the plan's order).
    ///
    /// Every position enters the KV cache, but the last layer's attention runs only for the rows
    /// whose output is used, the last `keep` (and from the instruction's first row on if that layer
    /// is tapped), and its output projection and MLP only for the last `keep` (transformers runs all
    /// of them and drops the rest at `lm_head`). The model runs every pass through
    /// [`Llama::forward_batch`]; this one-sequence form is the parity tests'.
    #[cfg(test)]
    pub fn forward(
        &self,
        x: &Tensor,
        state: &mut DecodeState,
        taps: Option<&TapPlan>,
        keep: usize,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let mut out = self.forward_batch(&mut [Pass {
            x: x.clone(),
            state,
            taps,
            keep,
        }])?;
        Ok(out.pop().expect("one output per pass"))
    }

    /// [`Llama::forward`] for several sequences at once, each with its own state, taps and kept
    /// tail: their rows are packed into one input, so every projection and MLP runs once over all of
    /// them, while attention stays within each sequence (its own keys, positions and causal mask).
    /// Each sequence gets what [`Llama::forward`] gives it alone, to the rounding of the products'
    /// larger row counts.
    pub fn forward_batch(&self, passes: &mut [Pass<'_>]) -> Result<Vec<(Tensor, Vec<Tensor>)>> {
        let last = self.layers.len().saturating_sub(1);
        let mut ropes = Vec::with_capacity(passes.len());
        // Per pass: its rows in the packed input, and the last layer's first attended row.
        let mut rows = Vec::with_capacity(passes.len());
        let mut last_rows = Vec::with_capacity(passes.len());
        for pass in passes.iter() {
            let (_, l, _) = pass.x.dims3()?;
            let (keep, state) = (pass.keep, &*pass.state);
            if keep == 0 || keep > l {
                return Err(ModelError::InvalidRequest(format!(
                    "{keep} output positions asked of a {l}-position pass"
                )));
            }
            if state.pos + l > state.capacity {
                return Err(ModelError::InvalidRequest(format!(
                    "sequence of {} positions exceeds the decode capacity {}",
                    state.pos + l,
                    state.capacity
                )));
            }
            ropes.push((
                state.cos.narrow(0, state.pos, l)?,
                state.sin.narrow(0, state.pos, l)?,
            ));
            let tail = l - keep;
            let last_from = match pass.taps {
                Some(plan) if !plan.heads_in(last).is_empty() => {
                    tail.min(plan.query().start.saturating_sub(state.pos))
                }
                _ => tail,
            };
            rows.push(l);
            last_rows.push((last_from, tail));
        }
        let inputs = passes
            .iter()
            .map(|p| p.x.to_dtype(self.dtype))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut x = Tensor::cat(&inputs, 1)?;
        let mut tapped: Vec<Vec<(usize, Tensor)>> = vec![Vec::new(); passes.len()];
        for (i, block) in self.layers.iter().enumerate() {
            let h = block.input_layernorm.forward(&x)?;
            let mut segments: Vec<AttentionSegment<'_>> = passes
                .iter_mut()
                .zip(&ropes)
                .enumerate()
                .map(|(s, (pass, (cos, sin)))| AttentionSegment {
                    rows: rows[s],
                    cos,
                    sin,
                    cache: &mut pass.state.caches[i],
                    taps: pass.taps.map(|p| (p, i)),
                    rows_used: if i == last { last_rows[s] } else { (0, 0) },
                })
                .collect();
            let (x1, t) = block.self_attn.forward(&h, &x, &mut segments)?;
            drop(segments);
            for (mine, t) in tapped.iter_mut().zip(t) {
                mine.extend(t);
            }
            if i == last {
                for (r, (_, output)) in rows.iter_mut().zip(&last_rows) {
                    *r -= output;
                }
            }
            x = block
                .mlp
                .forward(&block.post_attention_layernorm.forward(&x1)?, &x1)?;
        }
        let mut outputs = Vec::with_capacity(passes.len());
        let mut offset = 0;
        for ((pass, mut tapped), r) in passes.iter_mut().zip(tapped).zip(rows) {
            pass.state.pos += pass.x.dim(1)?;
            // Pieces of one head arrive chunk by chunk, in row order; a stable sort keeps that order.
            tapped.sort_by_key(|(order, _)| *order);
            let matrices = tapped
                .chunk_by(|a, b| a.0 == b.0)
                .map(|pieces| {
                    let parts: Vec<&Tensor> = pieces.iter().map(|(_, t)| t).collect();
                    Tensor::cat(&parts, 1)
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let kept = x.narrow(1, offset + r - pass.keep, pass.keep)?;
            outputs.push((self.norm.forward(&kept)?, matrices));
            offset += r;
        }
        Ok(outputs)
    }

    /// f32 logits `[n, vocab]` of `[n, hidden]` final hidden states.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        Ok(self.lm_head.forward(hidden)?.to_dtype(DType::F32)?)
    }

    /// f32 logits of the last position of a `[1, n, hidden]` output (the parity tests' decode loop).
    #[cfg(test)]
    pub fn last_logits(&self, hidden: &Tensor) -> Result<Tensor> {
        let l = hidden.dim(1)?;
        self.logits(&hidden.narrow(1, l - 1, 1)?.squeeze(0)?)?
            .squeeze(0)
            .map_err(Into::into)
    }
}

/// Additive mask `[rows, pos + rows.end]`: query row i (at position pos + i) sees keys 0..=pos + i.
fn causal_mask(rows: Range<usize>, pos: usize, device: &Device) -> Result<Tensor> {
    let keys = pos + rows.end;
    let n = rows.len();
    let data: Vec<f32> = rows
        .flat_map(|i| (0..keys).map(move |j| if j > pos + i { f32::NEG_INFINITY } else { 0.0 }))
        .collect();
    Ok(Tensor::from_vec(data, (n, keys), device)?)
}

/// Inverse frequencies as HF computes them in f32: 1/θ^(2i/d), then llama3 scaling when configured.
pub fn inv_freq(dims: &LlamaDims) -> Vec<f32> {
    let d = dims.head_dim;
    let base = dims.rope.theta as f32;
    let mut freqs: Vec<f32> = (0..d / 2)
        .map(|i| 1.0 / base.powf((2 * i) as f32 / d as f32))
        .collect();
    if let Some(s) = dims.rope.llama3 {
        let old = s.original_max_position_embeddings as f32;
        let (factor, low, high) = (
            s.factor as f32,
            s.low_freq_factor as f32,
            s.high_freq_factor as f32,
        );
        let low_wavelen = old / low;
        let high_wavelen = old / high;
        for f in &mut freqs {
            let wavelen = 2.0 * std::f32::consts::PI / *f;
            if wavelen > low_wavelen {
                *f /= factor;
            } else if wavelen >= high_wavelen {
                let smooth = (old / wavelen - low) / (high - low);
                *f = (1.0 - smooth) * *f / factor + smooth * *f;
            }
        }
    }
    freqs
}

/// RoPE in place on token-major rows of `width` values (one position each, in order): the first
/// `heads` heads of each row, of `cos.len() / rows` · 2 values each, are rotated by their row's
/// `[d/2]` cos and sin, as HF's `q·cos + rotate_half(q)·sin` does.
fn rotate_in_place(values: &mut [f32], width: usize, heads: usize, cos: &[f32], sin: &[f32]) {
    let rows = values.len() / width;
    let half = cos.len() / rows.max(1);
    values
        .par_chunks_mut(width)
        .zip(cos.par_chunks(half).zip(sin.par_chunks(half)))
        .for_each(|(row, (c, s))| rotate_row(&mut row[..heads * 2 * half], c, s));
}

crate::fast::simd_dispatch!(fn rotate_row(heads: &mut [f32], cos: &[f32], sin: &[f32]) => rotate_row_portable);

#[inline(always)]
fn rotate_row_portable<const FMA: bool>(heads: &mut [f32], cos: &[f32], sin: &[f32]) {
    let half = cos.len();
    for head in heads.chunks_exact_mut(2 * half) {
        let (x1, x2) = head.split_at_mut(half);
        for i in 0..half {
            let (a, b) = (x1[i], x2[i]);
            x1[i] = a * cos[i] - b * sin[i];
            x2[i] = b * cos[i] + a * sin[i];
        }
    }
}

/// `[capacity, d/2]` cos and sin tables in f32.
fn rope_tables(dims: &LlamaDims, capacity: usize, device: &Device) -> Result<(Tensor, Tensor)> {
    let freqs = inv_freq(dims);
    let half = freqs.len();
    let mut cos = Vec::with_capacity(capacity * half);
    let mut sin = Vec::with_capacity(capacity * half);
    for p in 0..capacity {
        for f in &freqs {
            let angle = p as f32 * f;
            cos.push(angle.cos());
            sin.push(angle.sin());
        }
    }
    Ok((
        Tensor::from_vec(cos, (capacity, half), device)?,
        Tensor::from_vec(sin, (capacity, half), device)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Llama3Scaling;
    use std::time::Duration;

    fn dims(llama3: Option<Llama3Scaling>) -> LlamaDims {
        LlamaDims {
            hidden: 64,
            intermediate: 128,
            layers: 1,
            heads: 4,
            kv_heads: 2,
            head_dim: 16,
            vocab: 10,
            rms_norm_eps: 1e-5,
            rope: Rope {
                theta: 500_000.0,
                llama3,
            },
        }
    }

    #[test]
    fn llama3_scaling_keeps_high_and_divides_low_frequencies() {
        let plain = inv_freq(&dims(None));
        let scaled = inv_freq(&dims(Some(Llama3Scaling {
            factor: 8.0,
            low_freq_factor: 1.0,
            high_freq_factor: 4.0,
            original_max_position_embeddings: 1024,
        })));
        // Wavelength 2π < 1024/4: untouched.
        assert_eq!(plain[0], scaled[0]);
        // The lowest frequency has a wavelength far above 1024: divided by the factor.
        let last = plain.len() - 1;
        assert!((scaled[last] - plain[last] / 8.0).abs() < 1e-12);
        assert!(scaled.iter().zip(&plain).all(|(s, p)| s <= p));
    }

    /// The eager path (what non-CPU devices run) and the fused CPU path give the same output and
    /// taps, on a prefill whose 600 rows span two eager chunks and ten fused blocks.
    #[test]
    fn eager_and_fused_attention_agree_with_taps() {
        let dev = Device::Cpu;
        let (pos, l, hq, hkv, hd) = (30, 600, 4, 2, 16);
        let zero = |o, i| Linear::new(Tensor::zeros((o, i), DType::F32, &dev).unwrap(), None);
        let attn = Attention {
            qkv_proj: zero((hq + 2 * hkv) * hd, 8),
            o_proj: zero(8, hq * hd),
            heads: hq,
            kv_heads: hkv,
            head_dim: hd,
        };
        let q = Tensor::randn(0f32, 1.0, (1, l, hq, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (1, pos + l, hkv, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (1, pos + l, hkv, hd), &dev).unwrap();
        let frames = [0..20, 40..100];
        let plan =
            TapPlan::new(&[(0, 3), (0, 1)], (1, hq), 480..560, &frames, pos + l, &dev).unwrap();
        let scale = 0.25;
        let (eager, eager_taps) = attn
            .eager(&q, &k, &v, pos, scale, Some((&plan, 0)))
            .unwrap();
        let request = TapRequest {
            heads: plan.heads_in(0),
            query: plan.query().clone(),
            frames: plan.frame_spans(),
        };
        let (fused, pieces, _) = CpuAttention::new(scale as f32, Some(pos), Some(request))
            .run(&q, &k, &v)
            .unwrap();
        let fused_taps = plan.take_pieces(pieces, Duration::ZERO).unwrap();
        let diff = crate::testing::max_abs_diff;
        assert!(diff(&eager, &fused) < 1e-5);
        // Eager taps come in one piece per chunk (rows 480..512, 512..560); join them per head.
        let mut joined = Vec::new();
        for slot in 0..2 {
            let parts: Vec<&Tensor> = eager_taps
                .iter()
                .filter(|(s, _)| *s == slot)
                .map(|(_, t)| t)
                .collect();
            joined.push(Tensor::cat(&parts, 1).unwrap());
        }
        assert_eq!(fused_taps.len(), 2);
        for (slot, matrix) in &fused_taps {
            assert_eq!(matrix.dims(), &[2, 80]);
            assert!(diff(matrix, &joined[*slot]) < 1e-6);
        }
    }

    #[test]
    fn rotation_in_place_matches_candles_rope() {
        let dev = Device::Cpu;
        let (l, heads, hd) = (5, 3, 8);
        let x = Tensor::randn(0f32, 1.0, (1, l, heads, hd), &dev).unwrap();
        let cos = Tensor::randn(0f32, 1.0, (l, hd / 2), &dev).unwrap();
        let sin = Tensor::randn(0f32, 1.0, (l, hd / 2), &dev).unwrap();
        let want = candle_nn::rotary_emb::rope_thd(&x, &cos, &sin).unwrap();
        let mut values: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let (c, s): (Vec<f32>, Vec<f32>) = (
            cos.flatten_all().unwrap().to_vec1().unwrap(),
            sin.flatten_all().unwrap().to_vec1().unwrap(),
        );
        // Rotate the first two heads of each row; the third (a V head) stays as it was.
        rotate_in_place(&mut values, heads * hd, 2, &c, &s);
        let want: Vec<Vec<Vec<f32>>> = want.squeeze(0).unwrap().to_vec3().unwrap();
        let orig: Vec<Vec<Vec<f32>>> = x.squeeze(0).unwrap().to_vec3().unwrap();
        for t in 0..l {
            for h in 0..heads {
                for i in 0..hd {
                    let got = values[(t * heads + h) * hd + i];
                    let expected = if h < 2 { want[t][h][i] } else { orig[t][h][i] };
                    assert!((got - expected).abs() < 1e-6, "t {t} head {h} dim {i}");
                }
            }
        }
    }

    #[test]
    fn causal_mask_hides_future_keys_only() {
        let m: Vec<Vec<f32>> = causal_mask(0..2, 1, &Device::Cpu)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert_eq!(m[0], vec![0.0, 0.0, f32::NEG_INFINITY]);
        assert_eq!(m[1], vec![0.0, 0.0, 0.0]);
        // A later chunk: rows 1..2 see all keys up to their own position.
        let m: Vec<Vec<f32>> = causal_mask(1..2, 1, &Device::Cpu)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert_eq!(m, vec![vec![0.0, 0.0, 0.0]]);
    }

    #[test]
    fn chunks_cover_all_rows_with_a_fixed_schedule() {
        let dev = Device::Cpu;
        let rows = |c: &[QueryChunk]| c.iter().map(|c| c.rows.clone()).collect::<Vec<_>>();
        assert_eq!(
            rows(&query_chunks(1200, 0, &dev).unwrap()),
            vec![0..512, 512..1024, 1024..1200]
        );
        let one = query_chunks(1, 7, &dev).unwrap();
        assert_eq!(rows(&one), vec![0..1]);
        assert!(one[0].mask.is_none());
    }
}
