//! The replay buffer: a fixed-capacity ring of n-step transitions over compactly stored frames.
//!
//! Each `u8` plane is stored once in a frame ring; a transition holds the ids of the planes of
//! its state and next state. Consecutive stacked states share all but one plane, so with frame
//! stacking memory grows by about one plane per transition, not k. A plane is reused when it is
//! byte-identical to the plane the previous transition's next state had in the same position.
//!
//! n-step returns are formed here: rewards wait in a window of up to n steps; when the window
//! is full its oldest step becomes a transition with R = Σ γ^i r_i and bootstrap discount γ^n.
//! At an episode end every waiting step is flushed with the rewards up to the end, discount 0
//! if the end was terminal and γ^m (m steps to the end) if it was only cut off.

use super::config::ReplaySampling;
use kerb_env::Pcg64;
use std::collections::VecDeque;
use thiserror::Error;

mod file;
mod log;
pub use file::ReplayFileError;
pub use log::{ReplayLog, ReplayLogError, ReplayMark};

/// Most stacked frames a state may have (the presets' validation bound).
pub const MAX_STACK: usize = 8;

/// Errors of the replay buffer.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ReplayError {
    /// A state has the wrong number of bytes.
    #[error("state has {got} bytes, expected {expected}")]
    StateSize {
        /// Bytes given.
        got: usize,
        /// Bytes of one state.
        expected: usize,
    },
    /// The action does not fit the action table.
    #[error("action {0} is out of range")]
    Action(usize),
    /// Sampling without replacement asked for more transitions than are stored.
    #[error("cannot draw {batch} distinct transitions from {len}")]
    TooFew {
        /// Batch size asked for.
        batch: usize,
        /// Transitions stored.
        len: usize,
    },
    /// The buffer's layout is not supported.
    #[error("invalid replay layout: {0}")]
    Layout(String),
}

/// How the buffer is laid out and how it forms returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReplayConfig {
    /// Transitions kept (older ones are dropped first).
    pub capacity: usize,
    /// Planes per state (stacked frames).
    pub planes: usize,
    /// Bytes per plane.
    pub plane_len: usize,
    /// Steps per return.
    pub n_step: usize,
    /// Discount of the returns.
    pub gamma: f64,
    /// How batches are drawn.
    pub sampling: ReplaySampling,
}

/// One transition as the buffer keeps it: its states' planes by their ids in the frame ring, the
/// n-step return and its discount already folded in.
#[derive(Clone, Copy, Debug)]
struct StoredTransition {
    state: [u64; MAX_STACK],
    next: [u64; MAX_STACK],
    action: u8,
    ret: f32,
    discount: f32,
}

#[derive(Clone, Copy, Debug)]
struct Pending {
    state: [u64; MAX_STACK],
    action: u8,
    reward: f64,
}

/// A sampled batch: states and next states as `u8` bytes back to back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// Batch size.
    pub len: usize,
    /// Buffer positions of the drawn transitions, in batch order.
    pub indices: Vec<usize>,
    /// `len` states.
    pub states: Vec<u8>,
    /// Actions taken.
    pub actions: Vec<usize>,
    /// n-step discounted rewards.
    pub returns: Vec<f32>,
    /// Bootstrap factor of each: γ^m, or 0 after a terminal step.
    pub discounts: Vec<f32>,
    /// `len` states reached after the return's last step.
    pub next_states: Vec<u8>,
}

/// The replay buffer.
#[derive(Clone, Debug)]
pub struct ReplayBuffer {
    config: ReplayConfig,
    frame_capacity: usize,
    frames: Vec<u8>,
    next_frame: u64,
    transitions: VecDeque<StoredTransition>,
    /// Transitions ever stored, evicted ones included: the log numbers transitions by it.
    stored_total: u64,
    previous_next: Option<[u64; MAX_STACK]>,
    pending: VecDeque<Pending>,
    pending_next: [u64; MAX_STACK],
}

impl ReplayBuffer {
    /// An empty buffer. The frame ring holds a quarter more planes than transitions, which
    /// covers the extra first plane of each episode for episodes of four or more steps.
    pub fn new(config: ReplayConfig) -> Result<Self, ReplayError> {
        if config.planes == 0 || config.planes > MAX_STACK {
            return Err(ReplayError::Layout(format!(
                "{} planes per state",
                config.planes
            )));
        }
        if config.capacity == 0 || config.n_step == 0 || config.plane_len == 0 {
            return Err(ReplayError::Layout(
                "zero capacity, n_step or plane size".into(),
            ));
        }
        let frame_capacity =
            config.capacity + config.capacity / 4 + 2 * config.planes * (config.n_step + 2);
        Ok(ReplayBuffer {
            config,
            frame_capacity,
            frames: Vec::new(),
            next_frame: 0,
            transitions: VecDeque::with_capacity(config.capacity.min(1 << 20)),
            stored_total: 0,
            previous_next: None,
            pending: VecDeque::new(),
            pending_next: [0; MAX_STACK],
        })
    }

    /// An empty buffer of the same layout (checked when this one was built, so it cannot fail
    /// as [`ReplayBuffer::new`] could).
    fn empty_like(&self) -> ReplayBuffer {
        ReplayBuffer {
            config: self.config,
            frame_capacity: self.frame_capacity,
            frames: Vec::new(),
            next_frame: 0,
            transitions: VecDeque::new(),
            stored_total: 0,
            previous_next: None,
            pending: VecDeque::new(),
            pending_next: [0; MAX_STACK],
        }
    }

    /// Its layout.
    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    /// Transitions stored.
    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    /// True when nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }

    /// Bytes of one state.
    pub fn state_len(&self) -> usize {
        self.config.planes * self.config.plane_len
    }

    /// Drops every transition, frame and waiting step (the layout stays).
    pub fn clear(&mut self) {
        self.frames.clear();
        self.next_frame = 0;
        self.transitions.clear();
        self.stored_total = 0;
        self.previous_next = None;
        self.pending.clear();
    }

    /// Records one step. `terminal` cuts the bootstrap; `episode_end` (or `terminal`) flushes
    /// the n-step window and starts a fresh episode.
    pub fn push(
        &mut self,
        state: &[u8],
        action: usize,
        reward: f64,
        next_state: &[u8],
        terminal: bool,
        episode_end: bool,
    ) -> Result<(), ReplayError> {
        for s in [state, next_state] {
            if s.len() != self.state_len() {
                return Err(ReplayError::StateSize {
                    got: s.len(),
                    expected: self.state_len(),
                });
            }
        }
        let action = u8::try_from(action).map_err(|_| ReplayError::Action(action))?;
        let k = self.config.planes;
        let state_ids = self.intern(state, self.previous_next);
        let mut shifted = [u64::MAX; MAX_STACK];
        shifted[..k - 1].copy_from_slice(&state_ids[1..k]);
        let next_ids = self.intern(next_state, Some(shifted));
        self.pending.push_back(Pending {
            state: state_ids,
            action,
            reward,
        });
        self.pending_next = next_ids;
        if terminal || episode_end {
            while !self.pending.is_empty() {
                self.emit_oldest(terminal);
            }
            self.previous_next = None;
        } else {
            if self.pending.len() == self.config.n_step {
                self.emit_oldest(false);
            }
            self.previous_next = Some(next_ids);
        }
        Ok(())
    }

    /// Ends the current episode without a terminal step (e.g. a run stopped mid-episode):
    /// waiting steps are stored with a bootstrap.
    pub fn end_episode(&mut self) {
        while !self.pending.is_empty() {
            self.emit_oldest(false);
        }
        self.previous_next = None;
    }

    fn emit_oldest(&mut self, terminal: bool) {
        let Some(first) = self.pending.front().copied() else {
            return;
        };
        let gamma = self.config.gamma;
        let mut ret = 0.0;
        let mut discount = 1.0;
        for p in &self.pending {
            ret += discount * p.reward;
            discount *= gamma;
        }
        self.pending.pop_front();
        self.transitions.push_back(StoredTransition {
            state: first.state,
            next: self.pending_next,
            action: first.action,
            ret: ret as f32,
            discount: if terminal { 0.0 } else { discount as f32 },
        });
        self.stored_total += 1;
        if self.transitions.len() > self.config.capacity {
            self.transitions.pop_front();
        }
    }

    /// Ids for the planes of `state`, reusing a candidate id when its plane is identical, or
    /// the previous plane of the same state (the repeated first frame of an episode).
    fn intern(&mut self, state: &[u8], candidates: Option<[u64; MAX_STACK]>) -> [u64; MAX_STACK] {
        let mut ids = [0u64; MAX_STACK];
        let plane_len = self.config.plane_len;
        for (i, plane) in state.chunks_exact(plane_len).enumerate() {
            let candidate = candidates
                .map(|c| c[i])
                .filter(|&id| self.frame(id) == Some(plane));
            let repeat = (i > 0 && self.frame(ids[i - 1]) == Some(plane)).then(|| ids[i - 1]);
            ids[i] = match candidate.or(repeat) {
                Some(id) => id,
                None => self.store(plane),
            };
        }
        ids
    }

    fn slot(&self, id: u64) -> usize {
        (id % self.frame_capacity as u64) as usize * self.config.plane_len
    }

    fn frame(&self, id: u64) -> Option<&[u8]> {
        let alive = id < self.next_frame && id + self.frame_capacity as u64 >= self.next_frame;
        alive.then(|| &self.frames[self.slot(id)..self.slot(id) + self.config.plane_len])
    }

    /// Writes a new plane, first dropping the transitions that still use the slot's old plane.
    fn store(&mut self, plane: &[u8]) -> u64 {
        let id = self.next_frame;
        if let Some(evicted) = id.checked_sub(self.frame_capacity as u64) {
            while self
                .transitions
                .front()
                .is_some_and(|t| oldest(t, self.config.planes) <= evicted)
            {
                self.transitions.pop_front();
            }
        }
        let at = self.slot(id);
        if at == self.frames.len() {
            self.frames.extend_from_slice(plane);
        } else {
            self.frames[at..at + plane.len()].copy_from_slice(plane);
        }
        self.next_frame += 1;
        id
    }

    /// Draws `batch` transitions into `out` (reusing its allocations).
    pub fn sample_into(
        &self,
        batch: usize,
        rng: &mut Pcg64,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        self.draw_into(batch, rng, out)?;
        self.copy_states(&out.indices, &mut out.states, &mut out.next_states);
        Ok(())
    }

    /// Draws `batch` transitions into `out`: their positions, actions, returns and discounts,
    /// and room for their states, which [`ReplayBuffer::copy_states`] fills (a share at a
    /// time, on any thread: the draw alone uses `rng`).
    pub fn draw_into(
        &self,
        batch: usize,
        rng: &mut Pcg64,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        out.indices = match self.config.sampling {
            ReplaySampling::Uniform => {
                if self.is_empty() {
                    return Err(ReplayError::TooFew { batch, len: 0 });
                }
                let len = self.len() as u32;
                (0..batch).map(|_| rng.below(len) as usize).collect()
            }
            ReplaySampling::RecencyWeighted => recency_weighted(self.len(), batch, rng)?,
        };
        out.len = batch;
        out.actions.clear();
        out.returns.clear();
        out.discounts.clear();
        for &i in &out.indices {
            let t = &self.transitions[i];
            out.actions.push(t.action as usize);
            out.returns.push(t.ret);
            out.discounts.push(t.discount);
        }
        let state_bytes = batch * self.state_len();
        out.states.resize(state_bytes, 0);
        out.next_states.resize(state_bytes, 0);
        Ok(())
    }

    /// Copies the states and next states of the transitions at `indices` (positions from
    /// [`ReplayBuffer::draw_into`]) back to back into `states` and `next_states`.
    pub fn copy_states(&self, indices: &[usize], states: &mut [u8], next_states: &mut [u8]) {
        let targets = states
            .chunks_exact_mut(self.state_len())
            .zip(next_states.chunks_exact_mut(self.state_len()));
        for (&i, (state, next)) in indices.iter().zip(targets) {
            let t = &self.transitions[i];
            self.copy_state(&t.state, state);
            self.copy_state(&t.next, next);
        }
    }

    /// Copies the states alone (not the next states) of the transitions at `indices` back to
    /// back into `states`.
    pub fn copy_states_only(&self, indices: &[usize], states: &mut [u8]) {
        for (&i, state) in indices
            .iter()
            .zip(states.chunks_exact_mut(self.state_len()))
        {
            self.copy_state(&self.transitions[i].state, state);
        }
    }

    fn copy_state(&self, ids: &[u64; MAX_STACK], out: &mut [u8]) {
        let planes = out.chunks_exact_mut(self.config.plane_len);
        for (&id, plane) in ids[..self.config.planes].iter().zip(planes) {
            let at = self.slot(id);
            plane.copy_from_slice(&self.frames[at..at + self.config.plane_len]);
        }
    }
}

fn oldest(t: &StoredTransition, planes: usize) -> u64 {
    t.state[..planes]
        .iter()
        .chain(&t.next[..planes])
        .copied()
        .min()
        .unwrap_or(0)
}

/// The seed code's draw: `batch` times, number the remaining transitions 1..M oldest first,
/// take one with probability j / (M(M+1)/2), remove it. One integer draw per pick, inverted in
/// closed form, then mapped past the removed indices: O(batch²), independent of the buffer size.
fn recency_weighted(len: usize, batch: usize, rng: &mut Pcg64) -> Result<Vec<usize>, ReplayError> {
    if batch > len {
        return Err(ReplayError::TooFew { batch, len });
    }
    let mut taken: Vec<usize> = Vec::with_capacity(batch);
    for remaining in (len - batch + 1..=len).rev() {
        let m = remaining as u64;
        let u = below_u64(rng, m * (m + 1) / 2);
        let rank = triangular_rank(u);
        // The rank-th remaining index (0-based rank − 1), skipping those already taken.
        let mut index = (rank - 1) as usize;
        let mut sorted = taken.clone();
        sorted.sort_unstable();
        for &t in &sorted {
            if t <= index {
                index += 1;
            }
        }
        taken.push(index);
    }
    Ok(taken)
}

/// The j ≥ 1 with j(j−1)/2 ≤ u < j(j+1)/2.
fn triangular_rank(u: u64) -> u64 {
    let mut j = ((1.0 + (1.0 + 8.0 * u as f64).sqrt()) / 2.0) as u64;
    while j > 1 && j * (j - 1) / 2 > u {
        j -= 1;
    }
    while j * (j + 1) / 2 <= u {
        j += 1;
    }
    j.max(1)
}

/// A uniform integer in [0, n), n ≥ 1, by Lemire's multiply-and-reject on 64-bit outputs.
fn below_u64(rng: &mut Pcg64, n: u64) -> u64 {
    let threshold = n.wrapping_neg() % n;
    loop {
        let m = rng.next_u64() as u128 * n as u128;
        if (m as u64) >= threshold {
            return (m >> 64) as u64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buffer(capacity: usize, planes: usize, n_step: usize, gamma: f64) -> ReplayBuffer {
        ReplayBuffer::new(ReplayConfig {
            capacity,
            planes,
            plane_len: 2,
            n_step,
            gamma,
            sampling: ReplaySampling::Uniform,
        })
        .unwrap()
    }

    /// A stacked state of `planes` planes whose newest plane is frame `t` (planes [t−k+1..t],
    /// clamped at 0 like a freshly reset stack).
    fn state(t: usize, planes: usize) -> Vec<u8> {
        (0..planes)
            .flat_map(|i| {
                let f = (t + i + 1).saturating_sub(planes) as u8;
                [f, f.wrapping_mul(3)]
            })
            .collect()
    }

    /// (state, action, return, discount, next state) of each stored transition.
    type Stored = (Vec<u8>, usize, f32, f32, Vec<u8>);

    fn all(b: &ReplayBuffer) -> Vec<Stored> {
        (0..b.len())
            .map(|i| {
                let t = &b.transitions[i];
                let (mut s, mut n) = (vec![0; b.state_len()], vec![0; b.state_len()]);
                b.copy_states(&[i], &mut s, &mut n);
                (s, t.action as usize, t.ret, t.discount, n)
            })
            .collect()
    }

    #[test]
    fn ring_wraps_and_keeps_the_newest() {
        let mut b = buffer(3, 1, 1, 0.9);
        for t in 0..5 {
            b.push(&state(t, 1), t, t as f64, &state(t + 1, 1), false, false)
                .unwrap();
        }
        let got = all(&b);
        assert_eq!(got.len(), 3);
        assert_eq!(got.iter().map(|x| x.1).collect::<Vec<_>>(), vec![2, 3, 4]);
        assert_eq!(got[0].0, state(2, 1));
        assert_eq!(got[2].4, state(5, 1));
        assert_eq!(got[1].3, 0.9);
    }

    #[test]
    fn stacked_frames_are_stored_once() {
        let mut b = buffer(100, 4, 1, 0.9);
        for t in 0..50 {
            b.push(&state(t, 4), 0, 0.0, &state(t + 1, 4), false, false)
                .unwrap();
        }
        // Frames 0..=50, once each.
        assert_eq!(b.next_frame, 51);
        let got = all(&b);
        assert!((0..50).all(|t| got[t].0 == state(t, 4) && got[t].4 == state(t + 1, 4)));
    }

    #[test]
    fn frame_ring_eviction_drops_dependent_transitions() {
        // Every push stores two new planes (unrelated states), so the frame ring, not the
        // transition capacity, bounds what is kept; what is kept must still read back intact.
        let mut b = buffer(8, 1, 1, 0.9);
        for t in 0..40u8 {
            let s = vec![t, 100];
            let n = vec![t, 200];
            b.push(&s, 1, 0.0, &n, false, true).unwrap();
        }
        let got = all(&b);
        assert!(!got.is_empty() && got.len() <= 8);
        for (s, _, _, _, n) in got {
            assert_eq!((s[1], n[1], s[0]), (100, 200, n[0]));
        }
    }

    #[test]
    fn n_step_returns_are_exact_at_episode_ends() {
        let mut b = buffer(100, 1, 3, 0.5);
        // Episode 1: rewards 1, 2, 4, 8, terminal at the 4th step.
        for (t, r) in [1.0, 2.0, 4.0, 8.0].into_iter().enumerate() {
            b.push(&state(t, 1), t, r, &state(t + 1, 1), t == 3, t == 3)
                .unwrap();
        }
        // Episode 2: rewards 1, 1, cut off (not terminal) after 2 steps.
        for t in 10..12 {
            b.push(&state(t, 1), t, 1.0, &state(t + 1, 1), false, t == 11)
                .unwrap();
        }
        let got = all(&b);
        let summary: Vec<(usize, f32, f32, Vec<u8>)> = got
            .into_iter()
            .map(|(_, a, r, d, n)| (a, r, d, n))
            .collect();
        assert_eq!(
            summary,
            vec![
                (0, 1.0 + 0.5 * 2.0 + 0.25 * 4.0, 0.125, state(3, 1)),
                (1, 2.0 + 0.5 * 4.0 + 0.25 * 8.0, 0.0, state(4, 1)),
                (2, 4.0 + 0.5 * 8.0, 0.0, state(4, 1)),
                (3, 8.0, 0.0, state(4, 1)),
                (10, 1.5, 0.25, state(12, 1)),
                (11, 1.0, 0.5, state(12, 1)),
            ]
        );
    }

    #[test]
    fn recency_weighting_is_proportional_to_rank_without_replacement() {
        let mut rng = Pcg64::from_seed(3);
        let mut counts = [0usize; 4];
        let draws = 60_000;
        for _ in 0..draws {
            counts[recency_weighted(4, 1, &mut rng).unwrap()[0]] += 1;
        }
        for (i, &c) in counts.iter().enumerate() {
            let expected = draws as f64 * (i + 1) as f64 / 10.0;
            assert!(
                (c as f64 - expected).abs() < 0.03 * draws as f64,
                "{counts:?}"
            );
        }
        // After the newest (rank 3 of 3) is taken, the rest are renumbered 1, 2: P(first
        // pick = 2, second = 1) = 3/6 · 2/3 = 1/3.
        let mut hits = 0;
        for _ in 0..draws {
            let pick = recency_weighted(3, 2, &mut rng).unwrap();
            assert_ne!(pick[0], pick[1]);
            hits += usize::from(pick == [2, 1]);
        }
        assert!((hits as f64 / draws as f64 - 1.0 / 3.0).abs() < 0.02);
        assert!(recency_weighted(2, 3, &mut rng).is_err());
    }

    #[test]
    fn triangular_rank_inverts_the_cumulative_weights() {
        let expected = [1, 2, 2, 3, 3, 3, 4, 4, 4, 4];
        for (u, &j) in expected.iter().enumerate() {
            assert_eq!(triangular_rank(u as u64), j);
        }
        let m = 2_000_000u64;
        assert_eq!(triangular_rank(m * (m + 1) / 2 - 1), m);
    }

    #[test]
    fn bad_sizes_are_errors() {
        let mut b = buffer(4, 1, 1, 0.9);
        assert_eq!(
            b.push(&[1], 0, 0.0, &[1, 2], false, false),
            Err(ReplayError::StateSize {
                got: 1,
                expected: 2
            })
        );
        assert!(
            b.sample_into(1, &mut Pcg64::from_seed(0), &mut Batch::default())
                .is_err()
        );
    }
}
