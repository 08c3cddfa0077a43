//! Greedy decoding after the prefill, free or constrained to NaVILA's trained answers.
//!
//! Constrained decoding walks a trie over the answers' token ids: at each step only the children of
//! the current node are candidates, the highest logit among them wins, and the answer is complete at
//! a leaf. It reuses the prefill's KV cache, so it costs one single-token forward per answer token.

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

/// Tokens chosen after the prefill, with each one's probability under the full softmax.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Generated {
    pub ids: Vec<u32>,
    pub probs: Vec<f32>,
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

/// Greedy loop. `next` runs one token through the model and returns the following logits.
pub(crate) fn generate(
    first_logits: Vec<f32>,
    decoding: Decoding,
    trie: &AnswerTrie,
    banned: &[bool],
    stop_ids: &[u32],
    max_new_tokens: usize,
    mut next: impl FnMut(u32) -> Result<Vec<f32>>,
) -> Result<Generated> {
    let mut out = Generated {
        ids: Vec::new(),
        probs: Vec::new(),
    };
    let mut logits = first_logits;
    match decoding {
        Decoding::Free => {
            while out.ids.len() < max_new_tokens {
                let id = argmax_of(&logits, 0..logits.len() as u32)
                    .ok_or_else(|| ModelError::InvalidRequest("empty logits".into()))?;
                out.probs.push(softmax_prob(&logits, id));
                out.ids.push(id);
                if stop_ids.contains(&id) || out.ids.len() == max_new_tokens {
                    break;
                }
                logits = next(id)?;
            }
        }
        Decoding::Constrained => {
            if banned.len() != trie.answers {
                return Err(ModelError::InvalidRequest(
                    "ban list does not match the answers".into(),
                ));
            }
            let alive = trie.alive(banned);
            if !alive[0] {
                return Err(ModelError::InvalidRequest(
                    "every answer is banned: constrained decoding has nothing left to produce"
                        .into(),
                ));
            }
            let mut at = 0;
            loop {
                let node = &trie.nodes[at];
                let live = node.children.iter().filter(|&&(_, c)| alive[c]);
                let Some(id) = argmax_of(&logits, live.clone().map(|&(t, _)| t)) else {
                    break;
                };
                out.probs.push(softmax_prob(&logits, id));
                out.ids.push(id);
                at = live
                    .map(|&(t, c)| (t, c))
                    .find(|&(t, _)| t == id)
                    .map(|(_, c)| c)
                    .expect("chosen among these children");
                let more = trie.nodes[at].children.iter().any(|&(_, c)| alive[c]);
                if !more {
                    break;
                }
                logits = next(id)?;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trie() -> AnswerTrie {
        AnswerTrie::new(&[vec![1, 2, 3], vec![1, 2, 4], vec![5]])
    }

    /// A fake model whose logits favour token `t` at step `i` per the script.
    fn scripted(script: Vec<Vec<f32>>) -> impl FnMut(u32) -> Result<Vec<f32>> {
        let mut i = 0;
        move |_| {
            i += 1;
            Ok(script[i].clone())
        }
    }

    #[test]
    fn constrained_follows_the_best_live_branch() {
        // Step 0 prefers 9 (not allowed) then 1; step 1 prefers 2; step 2 prefers 4 over 3.
        let script = || {
            vec![
                vec![0., 5., 0., 0., 0., 1., 0., 0., 0., 9.],
                vec![0., 0., 3., 0., 0., 0., 0., 0., 0., 0.],
                vec![0., 0., 0., 1., 2., 0., 0., 0., 0., 0.],
            ]
        };
        let g = generate(
            script()[0].clone(),
            Decoding::Constrained,
            &trie(),
            &[false; 3],
            &[],
            32,
            scripted(script()),
        )
        .unwrap();
        assert_eq!(g.ids, vec![1, 2, 4]);
        // With answer 1 banned, the same logits give answer 0.
        let g = generate(
            script()[0].clone(),
            Decoding::Constrained,
            &trie(),
            &[false, true, false],
            &[],
            32,
            scripted(script()),
        )
        .unwrap();
        assert_eq!(g.ids, vec![1, 2, 3]);
        assert!(
            generate(
                vec![0.; 10],
                Decoding::Constrained,
                &trie(),
                &[true; 3],
                &[],
                32,
                |_| Ok(vec![0.; 10])
            )
            .is_err()
        );
    }

    #[test]
    fn free_stops_on_stop_token_or_budget() {
        let g = generate(
            vec![0., 1., 0.],
            Decoding::Free,
            &trie(),
            &[false; 3],
            &[1],
            32,
            |_| Ok(vec![0.; 3]),
        )
        .unwrap();
        assert_eq!(g.ids, vec![1]);
        assert!((g.probs[0] - (1f32.exp() / (2.0 + 1f32.exp()))).abs() < 1e-6);
        let g = generate(
            vec![0., 0., 1.],
            Decoding::Free,
            &trie(),
            &[false; 3],
            &[1],
            4,
            |_| Ok(vec![0., 0., 1.]),
        )
        .unwrap();
        assert_eq!(g.ids, vec![2, 2, 2, 2]);
    }
}
