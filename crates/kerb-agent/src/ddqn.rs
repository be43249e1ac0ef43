//! The Double DQN agent: ε-greedy acting, the replay buffer, the TD target, the train step and
//! target syncs, in one readable place (`act`, `remember`, `learn`, then `train_on` and
//! `loss_gradient` for the update). How a batch's gradient is cut into fixed shards so that its
//! bits never depend on the thread count lives apart, in [`crate::sharded`].
//!
//! Target (van Hasselt's Double DQN): the online network picks a* = argmax Q_online(s′) and the
//! target network values it, y = R + γ^m · Q_target(s′, a*), with γ^m = 0 after a terminal step.
//! Loss: Huber (δ = 1) on the taken action, averaged over the batch, or, as the seed code's Keras
//! `fit` on a full target vector did, averaged over all 12 outputs (11 with zero error).

use super::checkpoint;
use super::config::{
    AgentConfig, ExplorationSchedule, LossReduction, TargetInit, TargetUpdateUnit,
};
use super::network::{Geometry, N_ACTIONS, NetworkError, QNetwork};
use super::optim::{Adam, clip_grad_norm};
use super::preprocess::Preprocessor;
use super::replay::{
    Batch, ReplayBuffer, ReplayConfig, ReplayError, ReplayLog, ReplayLogError, ReplayMark,
};
use crate::augment::{Planes, Shift, draw_shifts, shift_states};
use crate::sharded::{self, LossGradient, Shard, shard_ranges};
use crate::threads::UpdateThreads;
use kerb_env::Pcg64;
use std::collections::BTreeMap;
use std::path::Path;
use thiserror::Error;

/// Errors of the agent.
#[derive(Debug, Error)]
pub enum AgentError {
    /// The network refused its input or parameters.
    #[error(transparent)]
    Network(#[from] NetworkError),
    /// The replay buffer refused a transition or a draw.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The configuration cannot be used.
    #[error("invalid agent config: {0}")]
    Config(String),
    /// A state has the wrong size.
    #[error("state has {got} bytes, expected {expected}")]
    StateSize {
        /// Bytes given.
        got: usize,
        /// Bytes of one state.
        expected: usize,
    },
    /// A checkpoint could not be written or read.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The replay log could not be written or does not rebuild the buffer.
    #[error(transparent)]
    ReplayLog(#[from] ReplayLogError),
}

/// One ε-greedy decision.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Decision {
    /// Action index into the paper's table.
    pub action: usize,
    /// The largest Q-value of the state (logged as `q_values`).
    pub max_q: f32,
    /// True when the action was drawn at random.
    pub explored: bool,
}

/// Counters and exploration state that a checkpoint carries besides the weights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentProgress {
    /// `learn` calls so far (one per decision).
    pub decisions: u64,
    /// Gradient steps so far.
    pub gradient_steps: u64,
    /// Current ε.
    pub epsilon: f64,
}

/// The learner: online and target networks, Adam, replay and its own seeded RNG.
#[derive(Clone, Debug)]
pub struct DdqnAgent {
    config: AgentConfig,
    online: QNetwork,
    target: QNetwork,
    adam: Adam,
    replay: ReplayBuffer,
    rng: Pcg64,
    progress: AgentProgress,
    batch: Batch,
    /// The offsets of the last drawn batch's states, when the config shifts them.
    shifts: Vec<[Shift; 2]>,
    /// The threads a gradient step's shards and sums may run on: speed only, never the result.
    threads: UpdateThreads,
}

impl DdqnAgent {
    /// A fresh agent: weights, exploration and sampling all from `Pcg64::from_seed(seed)`.
    pub fn new(config: &AgentConfig, seed: u64) -> Result<Self, AgentError> {
        let mut rng = Pcg64::from_seed(seed);
        let geometry = geometry_of(config)?;
        let scale = config.preprocess.input_scale();
        let online = QNetwork::glorot(geometry, scale, &mut rng)?;
        let target = match config.target_init {
            TargetInit::Copy => online.clone(),
            TargetInit::Random => QNetwork::glorot(geometry, scale, &mut rng)?,
        };
        let progress = AgentProgress {
            decisions: 0,
            gradient_steps: 0,
            epsilon: config.exploration_initial_eps,
        };
        let adam = fresh_adam(config, &online);
        Self::from_parts(config, online, target, adam, rng, progress)
    }

    /// Assembles an agent from restored parts (an empty replay buffer).
    pub(crate) fn from_parts(
        config: &AgentConfig,
        online: QNetwork,
        target: QNetwork,
        adam: Adam,
        rng: Pcg64,
        progress: AgentProgress,
    ) -> Result<Self, AgentError> {
        validate(config)?;
        let geometry = *online.geometry();
        let replay = ReplayBuffer::new(ReplayConfig {
            capacity: config.buffer_size,
            planes: geometry.channels,
            plane_len: geometry.height * geometry.width,
            n_step: config.n_step,
            gamma: config.gamma,
            sampling: config.replay_sampling,
        })?;
        Ok(DdqnAgent {
            config: config.clone(),
            online,
            target,
            adam,
            replay,
            rng,
            progress,
            batch: Batch::default(),
            shifts: Vec::new(),
            threads: UpdateThreads::default(),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The online network.
    pub fn online(&self) -> &QNetwork {
        &self.online
    }

    /// The target network.
    pub fn target(&self) -> &QNetwork {
        &self.target
    }

    /// The optimizer and its state.
    pub fn adam(&self) -> &Adam {
        &self.adam
    }

    /// Counters and ε.
    pub fn progress(&self) -> AgentProgress {
        self.progress
    }

    /// The RNG's current state (saved in checkpoints).
    pub fn rng(&self) -> &Pcg64 {
        &self.rng
    }

    /// The replay buffer.
    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    /// Current ε.
    pub fn epsilon(&self) -> f64 {
        self.progress.epsilon
    }

    /// Decisions so far (`learn` calls).
    pub fn decisions(&self) -> u64 {
        self.progress.decisions
    }

    /// Gradient steps so far.
    pub fn gradient_steps(&self) -> u64 {
        self.progress.gradient_steps
    }

    /// Threads a gradient step may use (at least 1): its shards run on up to this many (more
    /// than `update_shards` sit out), its gradient sum and Adam step are cut into this many
    /// parts. Only the speed changes: every part is the same whoever runs it.
    pub fn set_threads(&mut self, threads: usize) {
        if self.threads.threads() != threads.max(1) {
            self.threads = UpdateThreads::new(threads);
        }
    }

    // ---------------------------------------------------------------- acting

    /// Q-values of one state under the online network.
    pub fn q_values(&self, state: &[u8]) -> Result<[f32; N_ACTIONS], AgentError> {
        self.check_state(state)?;
        let q = self.online.q_values(state, 1)?;
        let mut out = [0f32; N_ACTIONS];
        out.copy_from_slice(&q);
        Ok(out)
    }

    /// The greedy decision (ε = 0).
    pub fn greedy(&self, state: &[u8]) -> Result<Decision, AgentError> {
        let q = self.q_values(state)?;
        let action = argmax(&q);
        Ok(Decision {
            action,
            max_q: q[action],
            explored: false,
        })
    }

    /// The ε-greedy decision. The forward pass always runs, so `max_q` is logged either way.
    pub fn act(&mut self, state: &[u8]) -> Result<Decision, AgentError> {
        let mut decision = self.greedy(state)?;
        if self.rng.next_f64() < self.progress.epsilon {
            decision.action = self.rng.below(N_ACTIONS as u32) as usize;
            decision.explored = true;
        }
        Ok(decision)
    }

    // ---------------------------------------------------------------- memory

    /// Stores a step. `terminal`: the env really ended (no bootstrap); `episode_end`: the
    /// episode stops here for any reason, so the n-step window is flushed.
    pub fn remember(
        &mut self,
        state: &[u8],
        action: usize,
        reward: f32,
        next_state: &[u8],
        terminal: bool,
        episode_end: bool,
    ) -> Result<(), AgentError> {
        if action >= N_ACTIONS {
            return Err(ReplayError::Action(action).into());
        }
        self.replay.push(
            state,
            action,
            reward as f64,
            next_state,
            terminal,
            episode_end,
        )?;
        Ok(())
    }

    // ---------------------------------------------------------------- learning

    /// Call once per decision: counts it, trains every `train_frequency` decisions once the
    /// buffer holds more than `learning_starts` transitions (and at least a batch), moves ε
    /// along its schedule, and syncs the target when its unit is gradient steps. Returns the
    /// loss of the step taken, if any.
    pub fn learn(&mut self) -> Result<Option<f32>, AgentError> {
        self.progress.decisions += 1;
        let c = &self.config;
        let ready = self.replay.len() > c.learning_starts && self.replay.len() >= c.batch_size;
        let due = self
            .progress
            .decisions
            .is_multiple_of(c.train_frequency as u64);
        let linear = c.exploration_schedule == ExplorationSchedule::Linear;
        let loss = if ready && due {
            let loss = self.train_step()?;
            self.after_gradient_step()?;
            Some(loss)
        } else {
            None
        };
        if linear {
            self.progress.epsilon = linear_epsilon(&self.config, self.progress.decisions);
        }
        Ok(loss)
    }

    /// One gradient step on a sampled batch; returns its loss.
    pub fn train_step(&mut self) -> Result<f32, AgentError> {
        let mut batch = std::mem::take(&mut self.batch);
        let result = self.train_on(&mut batch);
        self.batch = batch;
        result
    }

    /// Double DQN's update on one sampled batch: the TD targets, the Huber loss and its
    /// gradient, the clipped Adam step. The gradient is computed in the config's fixed shards
    /// ([`crate::sharded`]), so its bits do not depend on the thread count.
    fn train_on(&mut self, batch: &mut Batch) -> Result<f32, AgentError> {
        let n = self.config.batch_size;
        self.replay.draw_into(n, &mut self.rng, batch)?;
        draw_shifts(
            self.config.augment_shift,
            n,
            &mut self.rng,
            &mut self.shifts,
        );
        let (loss, mut grads) = self.batch_loss_gradient(batch)?;
        if let Some(max_norm) = self.config.max_grad_norm {
            clip_grad_norm(&mut grads, max_norm);
        }
        let (adam, threads) = (&mut self.adam, &self.threads);
        adam.learning_rate = scheduled_learning_rate(&self.config, self.progress.gradient_steps);
        self.online
            .update(|params| adam.step_on(threads, params, &grads))?;
        Ok(loss)
    }

    /// The loss of a drawn batch and its gradient, shard by shard.
    fn batch_loss_gradient(&self, batch: &mut Batch) -> Result<LossGradient, AgentError> {
        let ranges = shard_ranges(batch.len, self.config.update_shards);
        let shards = sharded::split(batch, &ranges, self.online.geometry().state_len());
        sharded::loss_gradient(&self.threads, shards, |mut shard| {
            self.fill_states(&mut shard);
            self.loss_gradient(&shard)
        })
    }

    /// The Double DQN loss of a shard's transitions and its gradient: a* = argmax Q_online(s′),
    /// y = R + γ^m · Q_target(s′, a*), the Huber loss of Q_online(s, a) against y (normalised by
    /// the whole batch), and its backward pass.
    fn loss_gradient(&self, shard: &Shard<'_>) -> Result<LossGradient, AgentError> {
        let len = shard.actions.len();
        let (q_online_next, q_target_next) =
            QNetwork::q_values_pair(&self.online, &self.target, shard.next_states, len)?;
        let targets = td_targets(
            &q_online_next,
            &q_target_next,
            shard.returns,
            shard.discounts,
        );
        let (q, cache) = self.online.forward(shard.states, len)?;
        let (loss, dq) = huber_loss(
            &q,
            shard.actions,
            &targets,
            self.config.loss_reduction,
            shard.batch_len,
        );
        Ok((loss, self.online.backward(&cache, &dq)?))
    }

    /// Copies a shard's states out of the replay and, when the batch drew shifts, moves each
    /// by its own ([`crate::augment`]).
    fn fill_states(&self, shard: &mut Shard<'_>) {
        self.replay
            .copy_states(shard.indices, shard.states, shard.next_states);
        if self.shifts.is_empty() {
            return;
        }
        let geometry = self.online.geometry();
        let planes = Planes {
            channels: geometry.channels,
            height: geometry.height,
            width: geometry.width,
        };
        let (pad, shifts) = (self.config.augment_shift, &self.shifts[shard.rows.clone()]);
        let mut scratch = Vec::new();
        let state_shifts = shifts.iter().map(|pair| pair[0]);
        shift_states(shard.states, planes, pad, state_shifts, &mut scratch);
        let next_shifts = shifts.iter().map(|pair| pair[1]);
        shift_states(shard.next_states, planes, pad, next_shifts, &mut scratch);
    }

    fn after_gradient_step(&mut self) -> Result<(), AgentError> {
        self.progress.gradient_steps += 1;
        let c = &self.config;
        if c.exploration_schedule == ExplorationSchedule::Multiplicative
            && self.progress.epsilon > c.exploration_final_eps
        {
            self.progress.epsilon *= c.exploration_decay;
        }
        if c.target_update_unit == TargetUpdateUnit::Steps
            && self
                .progress
                .gradient_steps
                .is_multiple_of(c.target_update_interval)
        {
            self.sync_target()?;
        }
        Ok(())
    }

    /// Ends episode `episode` (0-based): flushes any n-step window still open and syncs the
    /// target if its unit is episodes and `episode` is a multiple of the interval (the seed
    /// code syncs after episodes 0, 5, 10, …).
    pub fn end_episode(&mut self, episode: u64) -> Result<(), AgentError> {
        self.replay.end_episode();
        let c = &self.config;
        if c.target_update_unit == TargetUpdateUnit::Episodes
            && episode.is_multiple_of(c.target_update_interval)
        {
            self.sync_target()?;
        }
        Ok(())
    }

    /// Plays `network` from now on: it becomes both the online and the target network (a
    /// distilled student in its first teacher's checkpoint).
    pub(crate) fn replace_networks(&mut self, network: QNetwork) {
        self.target = network.clone();
        self.online = network;
    }

    /// Empties the replay buffer (and its open n-step window), as after a load.
    pub fn clear_replay(&mut self) {
        self.replay.clear();
    }

    /// Moves the target network toward the online one: a copy when `target_update_tau` is 1,
    /// else the Polyak step target ← target + τ·(online − target).
    pub fn sync_target(&mut self) -> Result<(), AgentError> {
        let tau = self.config.target_update_tau;
        if tau >= 1.0 {
            // A copy, not the Polyak formula at τ = 1, which could differ from the online
            // weights in the last bit.
            self.target.copy_from(&self.online);
        } else {
            self.target.polyak_toward(&self.online, tau as f32)?;
        }
        Ok(())
    }

    // ---------------------------------------------------------------- checkpoints

    /// Writes weights, optimizer state, counters, ε, RNG state, config and `extra` to one
    /// safetensors file, atomically. The replay buffer is not included.
    pub fn save(&self, path: &Path, extra: &BTreeMap<String, String>) -> Result<(), AgentError> {
        Ok(checkpoint::save(self, path, extra)?)
    }

    /// Restores an agent saved by [`DdqnAgent::save`] and returns the caller's metadata with it.
    pub fn load(path: &Path) -> Result<(DdqnAgent, BTreeMap<String, String>), AgentError> {
        checkpoint::load(path)
    }

    /// Rebuilds the replay buffer as it was after `episodes` episodes from the log in `dir`
    /// (see [`ReplayLog::resume`]) and returns the log, ready for the next segment. On error
    /// the buffer is unchanged.
    pub fn resume_replay_log(
        &mut self,
        dir: &Path,
        episodes: u64,
        mark: ReplayMark,
    ) -> Result<ReplayLog, AgentError> {
        Ok(ReplayLog::resume(
            dir,
            episodes,
            mark,
            &mut self.replay,
            N_ACTIONS,
        )?)
    }

    fn check_state(&self, state: &[u8]) -> Result<(), AgentError> {
        let expected = self.online.geometry().state_len();
        if state.len() == expected {
            Ok(())
        } else {
            Err(AgentError::StateSize {
                got: state.len(),
                expected,
            })
        }
    }
}

/// The network geometry of a config's preprocessing.
pub fn geometry_of(config: &AgentConfig) -> Result<Geometry, AgentError> {
    let (c, h, w) = Preprocessor::new(config).shape();
    Ok(Geometry::new(c, h, w)?)
}

/// A zeroed Adam for `network`'s parameters with the config's learning rate and ε.
pub(crate) fn fresh_adam(config: &AgentConfig, network: &QNetwork) -> Adam {
    let lens: Vec<usize> = network.values().iter().map(Vec::len).collect();
    Adam::new(config.learning_rate, config.adam_epsilon, &lens)
}

fn validate(c: &AgentConfig) -> Result<(), AgentError> {
    let bad = |m: &str| Err(AgentError::Config(m.to_string()));
    if c.batch_size == 0 || c.train_frequency == 0 || c.target_update_interval == 0 {
        return bad("batch_size, train_frequency and target_update_interval must be positive");
    }
    if c.buffer_size < c.batch_size {
        return bad("buffer_size must be at least batch_size");
    }
    if !(0.0..=1.0).contains(&c.gamma) {
        return bad("gamma must be in [0, 1]");
    }
    if !(c.target_update_tau > 0.0 && c.target_update_tau <= 1.0) {
        return bad("target_update_tau must be in (0, 1]");
    }
    if c.augment_shift > crate::config::MAX_AUGMENT_SHIFT {
        return bad("augment_shift must be at most 16");
    }
    Ok(())
}

/// ε of the linear schedule after `decisions` decisions.
pub fn linear_epsilon(c: &AgentConfig, decisions: u64) -> f64 {
    linear_schedule(
        c.exploration_initial_eps,
        c.exploration_final_eps,
        c.exploration_steps,
        decisions,
    )
}

/// Adam's rate for the gradient step after `gradient_steps` steps: constant, or held at
/// `learning_rate` for `learning_rate_decay_start` steps, then linear to `learning_rate_final`
/// over `learning_rate_decay_steps`.
pub fn scheduled_learning_rate(c: &AgentConfig, gradient_steps: u64) -> f64 {
    match c.learning_rate_final {
        Some(last) => linear_schedule(
            c.learning_rate,
            last,
            c.learning_rate_decay_steps,
            gradient_steps.saturating_sub(c.learning_rate_decay_start),
        ),
        None => c.learning_rate,
    }
}

/// `start` moved linearly to `end` over `steps`, held at `end` from then on.
fn linear_schedule(start: f64, end: f64, steps: u64, t: u64) -> f64 {
    if t >= steps {
        return end;
    }
    start + (t as f64 / steps as f64) * (end - start)
}

/// Index of the largest value; the first one on ties (NumPy's `argmax`).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}

/// Double DQN targets: y_b = R_b + d_b · Q_target(s′_b, argmax_a Q_online(s′_b, a)), with the
/// Q-matrices row-major (batch, 12).
pub fn td_targets(
    q_online_next: &[f32],
    q_target_next: &[f32],
    returns: &[f32],
    discounts: &[f32],
) -> Vec<f32> {
    q_online_next
        .chunks_exact(N_ACTIONS)
        .zip(q_target_next.chunks_exact(N_ACTIONS))
        .zip(returns.iter().zip(discounts))
        .map(|((on, tg), (&r, &d))| r + d * tg[argmax(on)])
        .collect()
}

/// Huber loss (δ = 1) of an error and its derivative.
pub fn huber(error: f32) -> (f32, f32) {
    if error.abs() <= 1.0 {
        (0.5 * error * error, error)
    } else {
        (error.abs() - 0.5, error.signum())
    }
}

/// The loss and dLoss/dQ (rows, 12) of some rows of a batch of `batch_len`: Huber on
/// Q(s, a) − y for the taken actions, averaged over the whole batch (so that the shards of a
/// batch sum to its loss), and over the 12 outputs too for [`LossReduction::AllOutputs`].
pub fn huber_loss(
    q: &[f32],
    actions: &[usize],
    targets: &[f32],
    reduction: LossReduction,
    batch_len: usize,
) -> (f32, Vec<f32>) {
    let per_output = match reduction {
        LossReduction::TakenAction => 1.0,
        LossReduction::AllOutputs => N_ACTIONS as f32,
    };
    let norm = 1.0 / (batch_len as f32 * per_output);
    let mut dq = vec![0f32; q.len()];
    let mut loss = 0f32;
    for (b, (&a, &y)) in actions.iter().zip(targets).enumerate() {
        let (l, g) = huber(q[b * N_ACTIONS + a] - y);
        loss += l * norm;
        dq[b * N_ACTIONS + a] = g * norm;
    }
    (loss, dq)
}

/// Random 96×96 frames drawn from `Pcg64::from_seed(seed)`, for tests that fill a replay
/// buffer.
#[cfg(test)]
pub(crate) fn random_frames(seed: u64) -> impl FnMut() -> Vec<u8> {
    let mut rng = Pcg64::from_seed(seed);
    move || (0..96 * 96).map(|_| rng.below(256) as u8).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::Preset;

    #[test]
    fn double_dqn_target_uses_online_argmax_and_target_value() {
        let mut on = vec![0f32; 24];
        let mut tg = vec![0f32; 24];
        on[3] = 5.0; // online prefers action 3 in row 0 …
        tg[3] = 2.0;
        tg[7] = 9.0; // … although the target's max is elsewhere.
        on[12 + 11] = 1.0;
        tg[12 + 11] = -4.0;
        let y = td_targets(&on, &tg, &[1.0, 0.5], &[0.99, 0.0]);
        assert_eq!(y, vec![1.0 + 0.99 * 2.0, 0.5]);
        // Ties go to the first index.
        assert_eq!(argmax(&[1.0, 3.0, 3.0]), 1);
    }

    #[test]
    fn huber_and_its_gradient() {
        assert_eq!(huber(0.5), (0.125, 0.5));
        assert_eq!(huber(-3.0), (2.5, -1.0));
        let mut q = vec![0f32; 24];
        q[2] = 1.5; // error 1.5 - 1.0 = 0.5
        q[12 + 4] = -2.0; // error −2 − 1 = −3
        let (loss, dq) = huber_loss(&q, &[2, 4], &[1.0, 1.0], LossReduction::TakenAction, 2);
        assert!((loss - (0.125 + 2.5) / 2.0).abs() < 1e-7);
        assert_eq!((dq[2], dq[16]), (0.25, -0.5));
        assert_eq!(dq.iter().filter(|&&g| g != 0.0).count(), 2);
        let (loss12, dq12) = huber_loss(&q, &[2, 4], &[1.0, 1.0], LossReduction::AllOutputs, 2);
        assert!((loss12 - loss / 12.0).abs() < 1e-7);
        assert!((dq12[2] - 0.25 / 12.0).abs() < 1e-9);
    }

    #[test]
    fn schedules_follow_the_config() {
        let mut c = Preset::Kerb.hyperparameters().agent;
        c.exploration_steps = 100;
        assert_eq!(linear_epsilon(&c, 0), 1.0);
        assert!((linear_epsilon(&c, 50) - 0.51).abs() < 1e-12);
        assert_eq!(linear_epsilon(&c, 500), 0.02);
        c.learning_rate_final = None;
        assert_eq!(scheduled_learning_rate(&c, 10_000), c.learning_rate);
        c.learning_rate = 1e-3;
        c.learning_rate_final = Some(1e-4);
        c.learning_rate_decay_steps = 1_000;
        assert_eq!(scheduled_learning_rate(&c, 0), 1e-3);
        assert!((scheduled_learning_rate(&c, 500) - 5.5e-4).abs() < 1e-15);
        assert_eq!(scheduled_learning_rate(&c, 1_000), 1e-4);
        assert_eq!(scheduled_learning_rate(&c, 5_000), 1e-4);
        c.learning_rate_decay_start = 2_000;
        assert_eq!(scheduled_learning_rate(&c, 0), 1e-3);
        assert_eq!(scheduled_learning_rate(&c, 2_000), 1e-3);
        assert!((scheduled_learning_rate(&c, 2_500) - 5.5e-4).abs() < 1e-15);
        assert_eq!(scheduled_learning_rate(&c, 3_000), 1e-4);
        c.learning_rate_final = None;
        assert_eq!(scheduled_learning_rate(&c, 2_500), 1e-3);
    }

    #[test]
    fn a_polyak_sync_moves_the_target_tau_of_the_way_to_the_online_network() {
        let mut c = Preset::Seed.hyperparameters().agent;
        c.buffer_size = 64;
        c.target_update_tau = 0.25;
        c.target_update_unit = TargetUpdateUnit::Steps;
        c.target_update_interval = 2;
        let mut agent = DdqnAgent::new(&c, 3).unwrap();
        let s = vec![100u8; 96 * 96];
        let mut expected = agent.target().values().to_vec();
        for i in 0..14 {
            agent.remember(&s, i % 12, -0.1, &s, false, false).unwrap();
            let before = agent.gradient_steps();
            agent.learn().unwrap();
            let steps = agent.gradient_steps();
            if steps != before && steps.is_multiple_of(2) {
                let online = agent.online().values();
                for (t, o) in expected.iter_mut().zip(online) {
                    t.iter_mut().zip(o).for_each(|(t, o)| *t += 0.25 * (o - *t));
                }
            }
            assert_eq!(agent.target().values(), expected.as_slice(), "decision {i}");
        }
        // Four gradient steps (from the 11th decision), two syncs: the target moved, but is
        // not the online network.
        assert_eq!(agent.gradient_steps(), 4);
        assert_ne!(agent.target().values(), agent.online().values());
        c.target_update_tau = 0.0;
        assert!(DdqnAgent::new(&c, 3).is_err());
    }

    #[test]
    fn seed_agent_decays_epsilon_per_training_step_and_syncs_per_episode() {
        let mut c = Preset::Seed.hyperparameters().agent;
        c.buffer_size = 64;
        let mut agent = DdqnAgent::new(&c, 1).unwrap();
        assert_ne!(agent.online().values(), agent.target().values());
        let s = vec![100u8; 96 * 96];
        for i in 0..12 {
            agent.remember(&s, i % 12, -0.1, &s, false, false).unwrap();
            let stepped = agent.learn().unwrap();
            // Training starts with the 11th stored transition (len > 10).
            assert_eq!(stepped.is_some(), i >= 10, "decision {i}");
        }
        assert_eq!(agent.gradient_steps(), 2);
        assert!((agent.epsilon() - 0.9999f64.powi(2)).abs() < 1e-12);
        agent.end_episode(1).unwrap();
        assert_ne!(agent.online().values(), agent.target().values());
        agent.end_episode(5).unwrap();
        assert_eq!(agent.online().values(), agent.target().values());
    }

    /// An agent with `shards`, its buffer filled with 40 distinct transitions.
    fn filled_agent(shards: usize) -> DdqnAgent {
        shifting_agent(shards, 0)
    }

    /// [`filled_agent`] whose replayed states move up to `shift` pixels.
    fn shifting_agent(shards: usize, shift: usize) -> DdqnAgent {
        let mut c = Preset::Kerb.hyperparameters().agent;
        c.update_shards = shards;
        c.augment_shift = shift;
        c.n_step = 1;
        let mut agent = DdqnAgent::new(&c, 3).unwrap();
        let mut state = random_frames(9);
        for i in 0..40 {
            let (s, next) = (state(), state());
            let reward = (i % 7) as f32 * 0.3 - 0.5;
            agent
                .remember(&s, i % 12, reward, &next, i % 9 == 8, false)
                .unwrap();
        }
        agent
    }

    #[test]
    fn a_sharded_gradient_is_the_whole_batch_s_and_any_thread_count_gives_the_same_bits() {
        let (whole, halves) = (filled_agent(1), filled_agent(2));
        let mut batch = Batch::default();
        let mut rng = Pcg64::from_seed(5);
        whole.replay.draw_into(32, &mut rng, &mut batch).unwrap();
        let (loss, grads) = whole.batch_loss_gradient(&mut batch).unwrap();
        let (split_loss, split) = halves.batch_loss_gradient(&mut batch).unwrap();
        assert!(
            (loss - split_loss).abs() <= 1e-6 * loss.abs(),
            "{loss} {split_loss}"
        );
        for (a, b) in grads.iter().flatten().zip(split.iter().flatten()) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "{a} {b}");
        }
        // Whole training steps: the sharded agent on one, two and three threads agree to the
        // bit (with three, more threads than shards, only the sum and the Adam step use all).
        let mut alone = filled_agent(2);
        let mut others = [2, 3].map(|threads| {
            let mut agent = filled_agent(2);
            agent.set_threads(threads);
            agent
        });
        for _ in 0..3 {
            let loss = alone.train_step().unwrap();
            for other in &mut others {
                assert_eq!(loss, other.train_step().unwrap());
            }
        }
        for other in &others {
            assert_eq!(alone.online().values(), other.online().values());
            assert_eq!(alone.adam(), other.adam());
        }
        assert_ne!(alone.online().values(), filled_agent(2).online().values());
    }

    #[test]
    fn shifted_states_train_to_the_same_bits_on_any_thread_count() {
        let mut alone = shifting_agent(2, 4);
        let mut other = shifting_agent(2, 4);
        other.set_threads(2);
        let mut plain = filled_agent(2);
        for _ in 0..3 {
            let loss = alone.train_step().unwrap();
            assert_eq!(loss, other.train_step().unwrap());
            assert_ne!(
                loss,
                plain.train_step().unwrap(),
                "the shifts change the batch"
            );
        }
        assert_eq!(alone.online().values(), other.online().values());
        assert_eq!(alone.rng(), other.rng());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let c = Preset::Seed.hyperparameters().agent;
        let mut agent = DdqnAgent::new(&c, 0).unwrap();
        assert!(matches!(
            agent.act(&[0; 3]),
            Err(AgentError::StateSize { .. })
        ));
        let s = vec![0u8; 96 * 96];
        assert!(agent.remember(&s, 12, 0.0, &s, false, false).is_err());
    }
}
