//! Chunk executors: open-loop replay of `n_action_steps` actions per chunk, or ACT's temporal ensemble.
//!
//! Usage each control step: `if ex.needs_chunk() { ex.push_chunk(&policy(obs))? }; let a = ex.next_action()?;`

use std::collections::VecDeque;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ExecutorError {
    #[error("chunk of {got} actions, expected {expected}")]
    ChunkLength { expected: usize, got: usize },
    #[error("action {index} of the chunk has {got} dimensions, expected {expected}")]
    ActionDim { index: usize, expected: usize, got: usize },
    #[error("no action available: push a chunk first")]
    Empty,
    #[error("invalid executor setting: {0}")]
    Config(String),
}

/// Turns chunks `(K × A)` into one action per step.
pub trait ChunkExecutor {
    /// Whether the policy must predict a new chunk before the next action.
    fn needs_chunk(&self) -> bool;
    /// Hands over a newly predicted chunk (`K` actions of `A` values).
    fn push_chunk(&mut self, chunk: &[Vec<f32>]) -> Result<(), ExecutorError>;
    /// The action to execute now; advances one control step.
    fn next_action(&mut self) -> Result<Vec<f32>, ExecutorError>;
    /// Forgets everything (new episode).
    fn reset(&mut self);
}

fn check_chunk(chunk: &[Vec<f32>], k: usize, a: Option<usize>) -> Result<usize, ExecutorError> {
    if chunk.len() != k {
        return Err(ExecutorError::ChunkLength { expected: k, got: chunk.len() });
    }
    let dim = a.unwrap_or(chunk[0].len());
    for (index, action) in chunk.iter().enumerate() {
        if action.len() != dim {
            return Err(ExecutorError::ActionDim { index, expected: dim, got: action.len() });
        }
    }
    Ok(dim)
}

/// Executes the first `n_action_steps` actions of each chunk, then asks for a new one (LeRobot's action queue).
#[derive(Debug, Clone)]
pub struct OpenLoopExecutor {
    chunk_size: usize,
    n_action_steps: usize,
    queue: VecDeque<Vec<f32>>,
    action_dim: Option<usize>,
}

impl OpenLoopExecutor {
    pub fn new(chunk_size: usize, n_action_steps: usize) -> Result<Self, ExecutorError> {
        if n_action_steps == 0 || n_action_steps > chunk_size {
            return Err(ExecutorError::Config(format!("need 0 < n_action_steps ({n_action_steps}) <= chunk size ({chunk_size})")));
        }
        Ok(Self { chunk_size, n_action_steps, queue: VecDeque::new(), action_dim: None })
    }
}

impl ChunkExecutor for OpenLoopExecutor {
    fn needs_chunk(&self) -> bool {
        self.queue.is_empty()
    }

    fn push_chunk(&mut self, chunk: &[Vec<f32>]) -> Result<(), ExecutorError> {
        self.action_dim = Some(check_chunk(chunk, self.chunk_size, self.action_dim)?);
        self.queue = chunk[..self.n_action_steps].iter().cloned().collect();
        Ok(())
    }

    fn next_action(&mut self) -> Result<Vec<f32>, ExecutorError> {
        self.queue.pop_front().ok_or(ExecutorError::Empty)
    }

    fn reset(&mut self) {
        self.queue.clear();
        self.action_dim = None;
    }
}

/// ACT's temporal ensemble: a new chunk every step; the action for step t averages every prediction made
/// for t with weights `exp(−m·i)`, where `i = 0` is the *oldest* prediction (so older ones weigh more for
/// m > 0, as in ACT and LeRobot's `ACTTemporalEnsembler`).
#[derive(Debug, Clone)]
pub struct TemporalEnsembler {
    coeff: f64,
    chunk_size: usize,
    /// Predictions still covering the current or a future step: (step the chunk starts at, chunk).
    chunks: VecDeque<(usize, Vec<Vec<f32>>)>,
    step: usize,
    action_dim: Option<usize>,
}

impl TemporalEnsembler {
    pub fn new(coeff: f64, chunk_size: usize) -> Result<Self, ExecutorError> {
        if !coeff.is_finite() || chunk_size == 0 {
            return Err(ExecutorError::Config(format!(
                "temporal ensemble needs a finite coefficient and a chunk size > 0 (got {coeff}, {chunk_size})"
            )));
        }
        Ok(Self { coeff, chunk_size, chunks: VecDeque::new(), step: 0, action_dim: None })
    }
}

impl ChunkExecutor for TemporalEnsembler {
    fn needs_chunk(&self) -> bool {
        // A chunk per step: the newest one must start at the current step.
        self.chunks.back().is_none_or(|(start, _)| *start != self.step)
    }

    fn push_chunk(&mut self, chunk: &[Vec<f32>]) -> Result<(), ExecutorError> {
        self.action_dim = Some(check_chunk(chunk, self.chunk_size, self.action_dim)?);
        if !self.needs_chunk() {
            self.chunks.pop_back(); // a second chunk for the same step replaces the first
        }
        self.chunks.push_back((self.step, chunk.to_vec()));
        Ok(())
    }

    fn next_action(&mut self) -> Result<Vec<f32>, ExecutorError> {
        let dim = self.action_dim.ok_or(ExecutorError::Empty)?;
        let t = self.step;
        while self.chunks.front().is_some_and(|(start, _)| start + self.chunk_size <= t) {
            self.chunks.pop_front();
        }
        if self.chunks.is_empty() {
            return Err(ExecutorError::Empty);
        }
        let mut sum = vec![0f64; dim];
        let mut total = 0f64;
        // Oldest first: i = 0 gets weight exp(0) = 1.
        for (i, (start, chunk)) in self.chunks.iter().enumerate() {
            let w = (-self.coeff * i as f64).exp();
            for (s, v) in sum.iter_mut().zip(&chunk[t - start]) {
                *s += w * *v as f64;
            }
            total += w;
        }
        self.step += 1;
        Ok(sum.into_iter().map(|s| (s / total) as f32).collect())
    }

    fn reset(&mut self) {
        self.chunks.clear();
        self.step = 0;
        self.action_dim = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(values: &[f32]) -> Vec<Vec<f32>> {
        values.iter().map(|v| vec![*v]).collect()
    }

    #[test]
    fn open_loop_replays_n_action_steps() {
        let mut ex = OpenLoopExecutor::new(3, 2).unwrap();
        let mut out = Vec::new();
        let chunks = [chunk(&[1., 2., 3.]), chunk(&[10., 20., 30.]), chunk(&[100., 200., 300.])];
        let mut next = chunks.iter();
        for _ in 0..5 {
            if ex.needs_chunk() {
                ex.push_chunk(next.next().unwrap()).unwrap();
            }
            out.push(ex.next_action().unwrap()[0]);
        }
        assert_eq!(out, vec![1., 2., 10., 20., 100.]);
        assert_eq!(ex.push_chunk(&chunk(&[1., 2.])), Err(ExecutorError::ChunkLength { expected: 3, got: 2 }));
        assert!(OpenLoopExecutor::new(3, 4).is_err());
    }

    #[test]
    fn ensemble_matches_hand_computed_weights() {
        // K = 3, m = ln 2: weights 1, 1/2, 1/4 from oldest to newest.
        let mut ex = TemporalEnsembler::new(std::f64::consts::LN_2, 3).unwrap();
        let chunks = [chunk(&[1., 2., 3.]), chunk(&[10., 20., 30.]), chunk(&[100., 200., 300.]), chunk(&[1000., 0., 0.])];
        let mut out = Vec::new();
        for c in &chunks {
            assert!(ex.needs_chunk());
            ex.push_chunk(c).unwrap();
            assert!(!ex.needs_chunk());
            out.push(ex.next_action().unwrap()[0]);
        }
        let expect = [
            1.0,                                         // step 0: only chunk 0
            (2.0 + 0.5 * 10.0) / 1.5,                    // step 1: chunks 0, 1
            (3.0 + 0.5 * 20.0 + 0.25 * 100.0) / 1.75,    // step 2: chunks 0, 1, 2
            (30.0 + 0.5 * 200.0 + 0.25 * 1000.0) / 1.75, // step 3: chunk 0 expired
        ];
        for (a, e) in out.iter().zip(expect) {
            assert!((*a as f64 - e).abs() < 1e-4, "{out:?} vs {expect:?}");
        }
        ex.reset();
        assert_eq!(ex.next_action(), Err(ExecutorError::Empty));
    }
}
