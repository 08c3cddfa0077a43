//! Greedy decoding after the prefill, free or constrained to NaVILA's trained answers.
//!
//! Constrained decoding walks a trie over the answers' token ids: at each node only the live children
//! are candidates, the highest logit among them wins, and the answer is complete at a leaf. NaVILA's
//! trie branches at only a few nodes ("The" / "I", move / turn / stop, left / right, the number), so
//! the walk jumps forward: a node with one live child needs no logits, a forced prefix before the
//! first branch rides in the prefill ("The next action is" once the stop sentence is banned), and
//! the tokens decided since the last pass go through the model together, so a forward pass runs
//! only where the trie branches. The KV cache makes that pass the
//! same causal computation as feeding the tokens one by one.

pub use navheads_api::Decoding;

use crate::error::{ModelError, Result};

#[derive(Debug, Default)]
struct Node {
    children: Vec<(u32, usize)>,
    answer: Option<usize>,
}

/// Prefix trie over the token ids of the allowed answers.
#[derive(Debug)]
pub(crate) struct AnswerTrie {
    nodes: Vec<Node>,
    answers: usize,
}

impl AnswerTrie {
    pub fn new(answers: &[Vec<u32>]) -> Self {
        let mut nodes = vec![Node::default()];
        for (a, ids) in answers.iter().enumerate() {
            let mut at = 0;
            for &id in ids {
                at = match nodes[at].children.iter().find(|(t, _)| *t == id) {
                    Some(&(_, next)) => next,
                    None => {
                        nodes.push(Node::default());
                        let next = nodes.len() - 1;
                        nodes[at].children.push((id, next));
                        next
                    }
                };
            }
            nodes[at].answer = Some(a);
        }
        Self {
            nodes,
            answers: answers.len(),
        }
    }

    /// Per node: does an allowed answer end at or below it?
    fn alive(&self, banned: &[bool]) -> Vec<bool> {
        let mut alive = vec![false; self.nodes.len()];
        // Children always have larger indices than their parent, so a reverse sweep sees them first.
        for i in (0..self.nodes.len()).rev() {
            let own = self.nodes[i].answer.is_some_and(|a| !banned[a]);
            alive[i] = own || self.nodes[i].children.iter().any(|&(_, c)| alive[c]);
        }
        alive
    }
}

/// Tokens chosen after the prefill, with each one's probability under the full softmax where the
/// walk computed the logits before it (see [`generate`]).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Generated {
    pub ids: Vec<u32>,
    pub probs: Vec<Option<f32>>,
}

fn softmax_prob(logits: &[f32], id: u32) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f64 = logits.iter().map(|&l| f64::from(l - max).exp()).sum();
    (f64::from(logits[id as usize] - max).exp() / sum) as f32
}

fn argmax_of(logits: &[f32], candidates: impl Iterator<Item = u32>) -> Option<u32> {
    // Ties go to the lowest id, as torch.argmax does.
    candidates
        .filter(|&id| (id as usize) < logits.len())
        .fold(None, |best: Option<u32>, id| match best {
            Some(b) if logits[b as usize] > logits[id as usize] => Some(b),
            Some(b) if logits[b as usize] == logits[id as usize] && b < id => Some(b),
            _ => Some(id),
        })
}

/// How [`generate`] walks the answer trie.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Walk {
    pub decoding: Decoding,
    /// Constrained decoding only: forced tokens (a trie node with one live child) are taken without
    /// a forward pass of their own, and the tokens decided since the last pass go through the model
    /// together, so a pass runs only where the trie branches. `false` runs one single-token pass per
    /// answer token, the reference the jump-forward walk is tested against.
    pub jump_forward: bool,
    /// Free decoding's budget.
    pub max_new_tokens: usize,
}

/// Greedy decoding after the prompt, the walk driven by a closure (the tests' fake models).
/// `forward(tokens)` runs tokens through the model after those it
/// was given before and returns one row of logits per new position; its first call is the prefill,
/// which also returns the row of the prompt's last position (so `tokens.len() + 1` rows): with
/// jump-forward decoding a forced prefix before the trie's first branch rides in it.
///
/// Logits stay the model's own: the row that predicts token i always comes from the position of
/// token i − 1 in the same causal sequence, so the answer is the token-by-token one. A token's
/// probability is known when its row was computed; `wanted` marks the tokens whose probability the
/// caller needs (the first wanted one, else the first token, always gets one, at the cost of one
/// more pass when it sits in a forced tail that the walk never had to run).
#[cfg(test)]
pub(crate) fn generate(
    walk: Walk,
    trie: &AnswerTrie,
    banned: &[bool],
    stop_ids: &[u32],
    wanted: impl Fn(u32) -> bool,
    mut forward: impl FnMut(&[u32]) -> Result<Vec<Vec<f32>>>,
) -> Result<Generated> {
    let mut walker = Walker::new(walk, banned.to_vec(), stop_ids.to_vec());
    loop {
        match walker.next(trie, &wanted)? {
            Next::Pass(tokens) => walker.give(forward(&tokens)?)?,
            Next::Done(generated) => return Ok(generated),
        }
    }
}

/// What a [`Walker`] needs next.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Next {
    /// Run these tokens through the model after those it already ran (none before the prefill) and
    /// [`Walker::give`] the logit rows back.
    Pass(Vec<u32>),
    /// The walk is complete.
    Done(Generated),
}

/// [`generate`] as a state machine the caller drives, so several sequences can walk side by side
/// and share each forward pass (`crate::Navila::step_batch`). Every call to [`Walker::next`] replays
/// the walk from the first token over the rows received so far: the walk is a pure function of
/// those rows, so the replay decides exactly what the uninterrupted walk decided, and an answer is at
/// most a few dozen tokens.
#[derive(Debug)]
pub(crate) struct Walker {
    walk: Walk,
    banned: Vec<bool>,
    stop_ids: Vec<u32>,
    /// rows[i] predicts the walk's token i; once the prefill ran, `rows.len() == fed + 1`.
    rows: Vec<Vec<f32>>,
    /// Answer tokens the model has run.
    fed: usize,
    /// While a pass is out: the answer tokens the model will have run once its rows arrive.
    pending: Option<usize>,
}

impl Walker {
    pub fn new(walk: Walk, banned: Vec<bool>, stop_ids: Vec<u32>) -> Self {
        Self {
            walk,
            banned,
            stop_ids,
            rows: Vec::new(),
            fed: 0,
            pending: None,
        }
    }

    /// The next pass the walk needs, or its result.
    pub fn next(&mut self, trie: &AnswerTrie, wanted: &dyn Fn(u32) -> bool) -> Result<Next> {
        if self.pending.is_some() {
            return Err(ModelError::InvalidRequest(
                "the decoding walk asked for a pass whose logits never came".into(),
            ));
        }
        let mut ids: Vec<u32> = Vec::new();
        match self.walk.decoding {
            Decoding::Free => {
                while ids.len() < self.walk.max_new_tokens {
                    let i = ids.len();
                    if self.rows.len() <= i {
                        return Ok(self.ask(&ids, i));
                    }
                    let row = &self.rows[i];
                    let id = argmax_of(row, 0..row.len() as u32)
                        .ok_or_else(|| ModelError::InvalidRequest("empty logits".into()))?;
                    ids.push(id);
                    if self.stop_ids.contains(&id) {
                        break;
                    }
                }
            }
            Decoding::Constrained => {
                if self.banned.len() != trie.answers {
                    return Err(ModelError::InvalidRequest(
                        "ban list does not match the answers".into(),
                    ));
                }
                let alive = trie.alive(&self.banned);
                if !alive[0] {
                    return Err(ModelError::InvalidRequest(
                        "every answer is banned: constrained decoding has nothing left to produce"
                            .into(),
                    ));
                }
                let mut at = 0;
                loop {
                    let live: Vec<(u32, usize)> = trie.nodes[at]
                        .children
                        .iter()
                        .copied()
                        .filter(|&(_, c)| alive[c])
                        .collect();
                    let chosen = match live.as_slice() {
                        [] => break,
                        [only] if self.walk.jump_forward => *only,
                        _ => {
                            let i = ids.len();
                            if self.rows.len() <= i {
                                return Ok(self.ask(&ids, i));
                            }
                            let id = argmax_of(&self.rows[i], live.iter().map(|&(t, _)| t))
                                .ok_or_else(|| ModelError::InvalidRequest("empty logits".into()))?;
                            *live
                                .iter()
                                .find(|&&(t, _)| t == id)
                                .expect("chosen among these")
                        }
                    };
                    ids.push(chosen.0);
                    at = chosen.1;
                }
            }
        }
        // The prefill always runs (it carries the taps), and the wanted probability is always known.
        let target = ids.iter().position(|&id| wanted(id)).unwrap_or(0);
        if self.rows.len() <= target {
            return Ok(self.ask(&ids, target));
        }
        let probs = ids
            .iter()
            .enumerate()
            .map(|(i, &id)| self.rows.get(i).map(|row| softmax_prob(row, id)))
            .collect();
        Ok(Next::Done(Generated { ids, probs }))
    }

    fn ask(&mut self, ids: &[u32], upto: usize) -> Next {
        self.pending = Some(upto);
        Next::Pass(ids[self.fed..upto].to_vec())
    }

    /// The logit rows of the pass the last [`Walker::next`] asked for.
    pub fn give(&mut self, rows: Vec<Vec<f32>>) -> Result<()> {
        let upto = self.pending.take().ok_or_else(|| {
            ModelError::InvalidRequest("logits given to a decoding walk that asked for none".into())
        })?;
        let expected = upto - self.fed + usize::from(self.rows.is_empty());
        if rows.len() != expected {
            return Err(ModelError::InvalidRequest(format!(
                "the model returned {} logit rows for {expected} positions",
                rows.len()
            )));
        }
        self.rows.extend(rows);
        self.fed = upto;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trie() -> AnswerTrie {
        AnswerTrie::new(&[vec![1, 2, 3], vec![1, 2, 4], vec![5]])
    }

    /// A fake causal model: the row at a position is a pseudo-random function of the whole sequence
    /// up to it, so any walk that feeds the same tokens sees the same logits. Records each call's
    /// tokens.
    struct FakeModel {
        seq: Vec<u32>,
        vocab: usize,
        calls: Vec<Vec<u32>>,
    }

    impl FakeModel {
        fn new(prompt: &[u32], vocab: usize) -> Self {
            Self {
                seq: prompt.to_vec(),
                vocab,
                calls: Vec::new(),
            }
        }

        fn row(&self, upto: usize) -> Vec<f32> {
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for &t in &self.seq[..upto] {
                h = (h ^ u64::from(t)).wrapping_mul(0x0100_0000_01b3);
            }
            (0..self.vocab)
                .map(|v| {
                    let mut z = h ^ (v as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                    z = (z ^ (z >> 31)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                    (z >> 40) as f32 / (1u64 << 24) as f32 * 8.0
                })
                .collect()
        }

        fn forward(&mut self, tokens: &[u32]) -> Result<Vec<Vec<f32>>> {
            let first = self.calls.is_empty();
            self.calls.push(tokens.to_vec());
            let start = self.seq.len();
            self.seq.extend_from_slice(tokens);
            let from = if first { start } else { start + 1 };
            Ok((from..=self.seq.len()).map(|n| self.row(n)).collect())
        }
    }

    fn walk(jump_forward: bool) -> Walk {
        Walk {
            decoding: Decoding::Constrained,
            jump_forward,
            max_new_tokens: 32,
        }
    }

    /// Logits scripted per call: row r of call c.
    fn scripted(script: Vec<Vec<f32>>) -> impl FnMut(&[u32]) -> Result<Vec<Vec<f32>>> {
        let mut at = 0;
        move |tokens: &[u32]| {
            let n = if at == 0 {
                tokens.len() + 1
            } else {
                tokens.len()
            };
            let rows = script[at..at + n].to_vec();
            at += n;
            Ok(rows)
        }
    }

    #[test]
    fn constrained_follows_the_best_live_branch() {
        // Row 0 prefers 9 (not allowed) then 1; row 1 prefers 2; row 2 prefers 4 over 3.
        let script = || {
            vec![
                vec![0., 5., 0., 0., 0., 1., 0., 0., 0., 9.],
                vec![0., 0., 3., 0., 0., 0., 0., 0., 0., 0.],
                vec![0., 0., 0., 1., 2., 0., 0., 0., 0., 0.],
            ]
        };
        for jump in [false, true] {
            let g = generate(
                walk(jump),
                &trie(),
                &[false; 3],
                &[],
                |_| false,
                scripted(script()),
            )
            .unwrap();
            assert_eq!(g.ids, vec![1, 2, 4]);
            // With answer 1 banned, the same logits give answer 0.
            let g = generate(
                walk(jump),
                &trie(),
                &[false, true, false],
                &[],
                |_| false,
                scripted(script()),
            )
            .unwrap();
            assert_eq!(g.ids, vec![1, 2, 3]);
            assert!(
                generate(
                    walk(jump),
                    &trie(),
                    &[true; 3],
                    &[],
                    |_| false,
                    |_| Ok(vec![])
                )
                .is_err()
            );
        }
    }

    #[test]
    fn jump_forward_runs_the_model_only_where_the_trie_branches() {
        // Token by token: the prefill, then one pass per answer token but the last.
        let mut m = FakeModel::new(&[7, 8], 10);
        let g = generate(
            walk(false),
            &trie(),
            &[false; 3],
            &[],
            |_| false,
            |t| m.forward(t),
        )
        .unwrap();
        assert_eq!(m.calls.len(), g.ids.len());
        // Jump-forward, answer 2 banned: the root is forced to 1, then 2, then 3: the prefill alone
        // carries none of them (no branch needs logits) and only the first token's probability is
        // wanted.
        let mut m = FakeModel::new(&[7, 8], 10);
        let g = generate(
            walk(true),
            &trie(),
            &[false, true, true],
            &[],
            |_| false,
            |t| m.forward(t),
        )
        .unwrap();
        assert_eq!(g.ids, vec![1, 2, 3]);
        assert_eq!(m.calls, vec![Vec::<u32>::new()]);
        assert!(g.probs[0].is_some() && g.probs[1..].iter().all(Option::is_none));
        // Wanting token 3's probability feeds the forced tail up to it in one pass, in the prefill.
        let mut m = FakeModel::new(&[7, 8], 10);
        let g = generate(
            walk(true),
            &trie(),
            &[false, true, true],
            &[],
            |t| t == 3,
            |t| m.forward(t),
        )
        .unwrap();
        assert_eq!(m.calls, vec![vec![1, 2]]);
        assert!(g.probs[2].is_some());
        // Nothing banned: the root branches (1 or 5), then after 1 the forced 2 and the branch 3 / 4
        // need one pass of [1, 2].
        let mut m = FakeModel::new(&[0], 10);
        let g = generate(
            walk(true),
            &trie(),
            &[false; 3],
            &[],
            |_| false,
            |t| m.forward(t),
        )
        .unwrap();
        if g.ids[0] == 1 {
            assert_eq!(m.calls, vec![vec![], vec![1, 2]]);
        } else {
            assert_eq!((g.ids.clone(), m.calls.len()), (vec![5], 1));
        }
    }

    /// Over many random tries, prompts and ban lists, jump-forward gives the token-by-token answer and
    /// the same probability for every token both know, with fewer passes.
    #[test]
    fn jump_forward_equals_token_by_token_on_random_tries() {
        let mut state = 0x1234_5678_u64;
        let mut next = move |n: u64| {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 33) % n
        };
        let (mut passes_token, mut passes_jump) = (0, 0);
        for case in 0..300 {
            let answers: Vec<Vec<u32>> = (0..2 + next(8))
                .map(|_| {
                    // Shared prefixes are likely: tokens from a small alphabet.
                    (0..1 + next(6)).map(|_| next(4) as u32).collect()
                })
                .collect();
            let trie = AnswerTrie::new(&answers);
            let banned: Vec<bool> = (0..answers.len()).map(|_| next(4) == 0).collect();
            if !trie.alive(&banned)[0] {
                continue;
            }
            let prompt: Vec<u32> = (0..1 + next(5)).map(|_| next(16) as u32).collect();
            let wanted = |t: u32| t == 2;
            let mut a = FakeModel::new(&prompt, 16);
            let ga = generate(walk(false), &trie, &banned, &[], wanted, |t| a.forward(t)).unwrap();
            let mut b = FakeModel::new(&prompt, 16);
            let gb = generate(walk(true), &trie, &banned, &[], wanted, |t| b.forward(t)).unwrap();
            assert_eq!(ga.ids, gb.ids, "case {case}: {answers:?} banned {banned:?}");
            for (pa, pb) in ga.probs.iter().zip(&gb.probs) {
                if let Some(pb) = pb {
                    assert_eq!(Some(*pb), *pa, "case {case}");
                }
            }
            let first_wanted = gb.ids.iter().position(|&t| wanted(t)).unwrap_or(0);
            assert!(gb.probs[first_wanted].is_some(), "case {case}");
            passes_token += a.calls.len();
            passes_jump += b.calls.len();
        }
        assert!(
            passes_jump < passes_token,
            "{passes_jump} vs {passes_token}"
        );
    }

    #[test]
    fn free_stops_on_stop_token_or_budget() {
        let free = |max_new_tokens| Walk {
            decoding: Decoding::Free,
            jump_forward: true,
            max_new_tokens,
        };
        let g = generate(
            free(32),
            &trie(),
            &[false; 3],
            &[1],
            |_| false,
            |t| Ok(vec![vec![0., 1., 0.]; t.len() + 1]),
        )
        .unwrap();
        assert_eq!(g.ids, vec![1]);
        assert!((g.probs[0].unwrap() - (1f32.exp() / (2.0 + 1f32.exp()))).abs() < 1e-6);
        let mut calls = 0;
        let g = generate(
            free(4),
            &trie(),
            &[false; 3],
            &[1],
            |_| false,
            |t| {
                calls += 1;
                Ok(vec![
                    vec![0., 0., 1.];
                    if calls == 1 { t.len() + 1 } else { t.len() }
                ])
            },
        )
        .unwrap();
        assert_eq!(g.ids, vec![2, 2, 2, 2]);
        // The prefill and one pass per token but the last.
        assert_eq!(calls, 4);
    }
}
