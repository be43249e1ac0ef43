//! Policy distillation, the `distil-K` rule: once a run has trained, one network is taught to
//! act as its `top-K` checkpoints do together (Rusu et al., "Policy Distillation", 2016), so
//! the run plays one network's forward pass per decision where `top-K` plays K.
//!
//! - Teachers: the run's K checkpoints with the highest validation means, as `top-K` ranks them.
//! - Lesson: the state of every transition in the run's final replay buffer; each state's
//!   target is the mean of the teachers' Q-values on it.
//! - Student: starts as the first teacher's network and takes `distil_updates` Adam steps on
//!   batches of the run's batch size, drawn uniformly from the lesson. The loss is the KL
//!   divergence of softmax(Q_student / τ) from softmax(Q_teachers / τ), τ = [`TEMPERATURE`]
//!   (Rusu et al.'s: the teachers' greedy choices, sharpened, not their values). The learning
//!   rate falls linearly from [`LEARNING_RATE`] to 0, and the gradient is clipped at the run's
//!   norm.
//! - The student is validated on the run's validation tracks and saved as the checkpoint
//!   `distil-K-N` (N its updates). It is the policy whatever it scores there; the score is recorded.
//!
//! The step spends no environment decision on teaching. Its bits do not depend on the thread
//! count: the gradient is summed over the run's fixed shards ([`crate::sharded`]), and the
//! teachers' targets are computed in fixed chunks. The draws come from the run seed. A stopped
//! step is started again from the beginning, and gives the same network.

use super::eval::{EvalSettings, evaluate_agent};
use super::events::{CheckpointKind, CheckpointRecord};
use super::policy::{Policy, PolicyMember, PolicyRule, Validation, slot_path};
use super::train::meta;
use super::{CancelToken, Hyperparameters, RunEvent, RunObserver};
use crate::ddqn::DdqnAgent;
use crate::network::{N_ACTIONS, QNetwork};
use crate::optim::{Adam, clip_grad_norm};
use crate::replay::ReplayBuffer;
use crate::sharded::{self, LossGradient, shard_ranges};
use crate::threads::UpdateThreads;
use anyhow::{Context, ensure};
use kerb_env::Pcg64;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

/// The student's first learning rate; it falls linearly to 0 over the updates.
pub const LEARNING_RATE: f64 = 1e-4;
/// The softmax temperature of both the student's and the teachers' Q-values.
pub const TEMPERATURE: f32 = 0.01;
/// Added to the run seed to seed the student's draws, so they are not the draws that
/// initialised the run's weights.
const DRAW_SEED_OFFSET: u64 = 1 << 32;
/// States whose teachers' targets are computed together (any thread computes any chunk).
const TARGET_CHUNK: usize = 256;
/// Updates between looks at the cancel token.
const CANCEL_EVERY: u64 = 100;

/// Checkpoint metadata the student's file adds to its first teacher's.
pub mod student_meta {
    /// The student's mean return on the run's validation tracks.
    pub const VALIDATION_MEAN: &str = "distil.validation_mean";
    /// Its teachers, first the one it started as (JSON list of policy members).
    pub const TEACHERS: &str = "distil.teachers";
}

/// The checkpoint slot of a student of `teachers` taught `updates` steps: `distil-K-N`, so
/// arms that share a run but distil it differently keep their own students.
pub fn student_slot(teachers: usize, updates: u64) -> String {
    format!("{}-{updates}", PolicyRule::Distil(teachers))
}

/// What a finished run distils: the run's files, settings and final replay buffer.
pub struct FinishedRun<'a> {
    /// The run directory.
    pub out_dir: &'a Path,
    /// The run's hyperparameters.
    pub hyperparameters: &'a Hyperparameters,
    /// The run seed.
    pub seed: u64,
    /// Every validation, in the order they ran.
    pub validations: &'a [Validation],
    /// Episodes trained.
    pub episodes: u64,
    /// Env frames trained.
    pub global_step: u64,
    /// The replay buffer as training left it.
    pub replay: &'a ReplayBuffer,
    /// Threads for the updates and the validation (speed only).
    pub threads: usize,
}

/// The `distil-K` policy of a finished run: its student, taught now or read back from an
/// earlier step that saved it, and reported to `observer` as the `distilled` checkpoint.
/// `None` when `cancel` stopped the teaching or the validation.
pub fn distil(
    run: &FinishedRun<'_>,
    teachers: usize,
    observer: &mut dyn RunObserver,
    cancel: &CancelToken,
) -> anyhow::Result<Option<Policy>> {
    let rule = PolicyRule::Distil(teachers);
    let members = rule.ranked_members(run.validations, run.episodes);
    let slot = student_slot(teachers, run.hyperparameters.run.distil_updates);
    let path = slot_path(run.out_dir, &slot);
    let validation_mean = match saved_validation(&path)? {
        Some(mean) => mean,
        None => match teach_and_save(run, &members, &path, cancel)? {
            Some(mean) => mean,
            None => return Ok(None),
        },
    };
    observer.on_event(&RunEvent::Checkpoint(CheckpointRecord {
        kind: CheckpointKind::Distilled,
        episode: run.episodes,
        global_step: run.global_step,
        path: path.clone(),
        eval_mean_return: Some(validation_mean),
    }))?;
    Ok(Some(Policy {
        rule,
        members: vec![PolicyMember {
            episode: run.episodes,
            checkpoint: slot,
            validation_mean: Some(validation_mean),
        }],
        teachers: members,
    }))
}

/// The validation mean a saved student records, if one was saved (files are written whole).
fn saved_validation(path: &Path) -> anyhow::Result<Option<f64>> {
    if !path.exists() {
        return Ok(None);
    }
    let metadata = crate::checkpoint::read_metadata(path)
        .with_context(|| format!("Failed to read {}", path.display()))?;
    let mean = metadata
        .get(student_meta::VALIDATION_MEAN)
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("{} records no validation", path.display()))?;
    Ok(Some(mean))
}

/// Teaches the student, validates it and saves it at `path`; its validation mean, or `None`
/// if cancelled.
fn teach_and_save(
    run: &FinishedRun<'_>,
    members: &[PolicyMember],
    path: &Path,
    cancel: &CancelToken,
) -> anyhow::Result<Option<f64>> {
    let mut teachers = Vec::with_capacity(members.len());
    for file in members
        .iter()
        .map(|m| slot_path(run.out_dir, &m.checkpoint))
    {
        let (agent, metadata) =
            DdqnAgent::load(&file).with_context(|| format!("Failed to load {}", file.display()))?;
        teachers.push((agent, metadata));
    }
    let networks: Vec<QNetwork> = teachers.iter().map(|(a, _)| a.online().clone()).collect();
    let threads = UpdateThreads::new(run.threads);
    let lesson = Lesson {
        teachers: &networks,
        replay: run.replay,
        batch_size: run.hyperparameters.agent.batch_size,
        shards: run.hyperparameters.agent.update_shards,
        max_grad_norm: run.hyperparameters.agent.max_grad_norm,
        adam_epsilon: run.hyperparameters.agent.adam_epsilon,
        updates: run.hyperparameters.run.distil_updates,
        seed: run.seed.wrapping_add(DRAW_SEED_OFFSET),
    };
    let started = std::time::Instant::now();
    let Some(student) = lesson.teach(&threads, cancel)? else {
        return Ok(None);
    };
    tracing::info!(
        updates = lesson.updates,
        states = run.replay.len(),
        seconds = started.elapsed().as_secs_f64(),
        "student taught"
    );
    let (mut agent, mut metadata) = teachers.swap_remove(0);
    agent.replace_networks(student);
    let settings = EvalSettings::for_training(run.hyperparameters, run.threads);
    let summary = evaluate_agent(
        std::slice::from_ref(&agent),
        &settings,
        &mut |_| Ok(()),
        cancel,
    )?;
    let Some(summary) = summary.filter(|s| s.count == settings.episodes) else {
        return Ok(None);
    };
    metadata.insert(
        student_meta::VALIDATION_MEAN.into(),
        summary.mean.to_string(),
    );
    metadata.insert(
        student_meta::TEACHERS.into(),
        serde_json::to_string(members)?,
    );
    metadata.insert(meta::EPISODE.into(), run.episodes.to_string());
    save_student(&agent, path, &metadata)?;
    tracing::info!(validation_mean = summary.mean, "student validated");
    Ok(Some(summary.mean))
}

fn save_student(
    agent: &DdqnAgent,
    path: &Path,
    metadata: &BTreeMap<String, String>,
) -> anyhow::Result<()> {
    agent
        .save(path, metadata)
        .with_context(|| format!("Failed to write {}", path.display()))
}

/// The teaching itself: teachers, the replay buffer whose states they teach on, and the
/// update's settings.
pub struct Lesson<'a> {
    /// The teachers' networks, first the one the student starts as.
    pub teachers: &'a [QNetwork],
    /// The states taught on: every stored transition's state.
    pub replay: &'a ReplayBuffer,
    /// States per update.
    pub batch_size: usize,
    /// Fixed shards each update's gradient is summed over.
    pub shards: usize,
    /// Gradient-norm clip, if any.
    pub max_grad_norm: Option<f64>,
    /// Adam's ε.
    pub adam_epsilon: f64,
    /// Adam steps.
    pub updates: u64,
    /// Seed of the batches' draws.
    pub seed: u64,
}

impl Lesson<'_> {
    /// The student after its updates; `None` if `cancel` was set first.
    pub fn teach(
        &self,
        threads: &UpdateThreads,
        cancel: &CancelToken,
    ) -> anyhow::Result<Option<QNetwork>> {
        ensure!(!self.teachers.is_empty(), "distillation needs a teacher");
        ensure!(!self.replay.is_empty(), "distillation needs stored states");
        let updates = self.updates;
        let targets = self.teacher_targets(threads)?;
        let mut student = self.teachers[0].clone();
        let lens: Vec<usize> = student.values().iter().map(Vec::len).collect();
        let mut adam = Adam::new(LEARNING_RATE, self.adam_epsilon, &lens);
        let mut rng = Pcg64::from_seed(self.seed);
        let ranges = shard_ranges(self.batch_size, self.shards);
        let len = u32::try_from(self.replay.len()).context("too many stored states")?;
        for update in 0..updates {
            if update % CANCEL_EVERY == 0 && cancel.is_cancelled() {
                return Ok(None);
            }
            let drawn: Vec<usize> = (0..self.batch_size)
                .map(|_| rng.below(len) as usize)
                .collect();
            let shards: Vec<&[usize]> = ranges.iter().map(|r| &drawn[r.clone()]).collect();
            let (_, mut grads) = sharded::loss_gradient(threads, shards, |rows| {
                self.shard_gradient(&student, &targets, rows)
            })?;
            if let Some(max_norm) = self.max_grad_norm {
                clip_grad_norm(&mut grads, max_norm);
            }
            adam.learning_rate = LEARNING_RATE * (1.0 - update as f64 / updates as f64);
            student.update(|params| adam.step_on(threads, params, &grads))?;
        }
        Ok(Some(student))
    }

    /// The mean of the teachers' Q-values on every stored state, `N_ACTIONS` per state in
    /// buffer order; chunks of [`TARGET_CHUNK`] states on any thread.
    fn teacher_targets(&self, threads: &UpdateThreads) -> anyhow::Result<Vec<f32>> {
        let chunks: Vec<Range<usize>> = (0..self.replay.len())
            .step_by(TARGET_CHUNK)
            .map(|start| start..(start + TARGET_CHUNK).min(self.replay.len()))
            .collect();
        let scale = 1.0 / self.teachers.len() as f32;
        let parts = threads.map(chunks, |chunk| -> anyhow::Result<Vec<f32>> {
            let indices: Vec<usize> = chunk.collect();
            let states = self.states_of(&indices);
            let mut sum = vec![0f32; indices.len() * N_ACTIONS];
            for teacher in self.teachers {
                let q = teacher.q_values(&states, indices.len())?;
                sum.iter_mut().zip(q).for_each(|(s, q)| *s += q);
            }
            sum.iter_mut().for_each(|s| *s *= scale);
            Ok(sum)
        });
        let mut targets = Vec::with_capacity(self.replay.len() * N_ACTIONS);
        for part in parts {
            targets.extend(part?);
        }
        Ok(targets)
    }

    fn states_of(&self, indices: &[usize]) -> Vec<u8> {
        let mut states = vec![0u8; indices.len() * self.replay.state_len()];
        self.replay.copy_states_only(indices, &mut states);
        states
    }

    /// One shard's distillation loss (normalised by the whole batch) and its gradient.
    fn shard_gradient(
        &self,
        student: &QNetwork,
        targets: &[f32],
        rows: &[usize],
    ) -> anyhow::Result<LossGradient> {
        let states = self.states_of(rows);
        let (q, cache) = student.forward(&states, rows.len())?;
        let mut dq = vec![0f32; q.len()];
        let mut loss = 0f32;
        let norm = 1.0 / self.batch_size as f32;
        for ((q, dq), &i) in q
            .chunks_exact(N_ACTIONS)
            .zip(dq.chunks_exact_mut(N_ACTIONS))
            .zip(rows)
        {
            let target = &targets[i * N_ACTIONS..(i + 1) * N_ACTIONS];
            let (row_loss, row_dq) = kl_of_sharpened(target, q, TEMPERATURE);
            loss += row_loss * norm;
            dq.iter_mut().zip(row_dq).for_each(|(d, g)| *d = g * norm);
        }
        Ok((loss, student.backward(&cache, &dq)?))
    }
}

/// KL(p ‖ s) for p = softmax(teacher / τ), s = softmax(student / τ), and its gradient with
/// respect to the student's values, (s − p) / τ.
pub fn kl_of_sharpened(
    teacher: &[f32],
    student: &[f32],
    temperature: f32,
) -> (f32, [f32; N_ACTIONS]) {
    let log_p = log_softmax(teacher, temperature);
    let log_s = log_softmax(student, temperature);
    let mut loss = 0f32;
    let mut gradient = [0f32; N_ACTIONS];
    for a in 0..N_ACTIONS {
        let (p, s) = (log_p[a].exp(), log_s[a].exp());
        if p > 0.0 {
            loss += p * (log_p[a] - log_s[a]);
        }
        gradient[a] = (s - p) / temperature;
    }
    (loss, gradient)
}

/// log softmax(values / τ), computed from the largest value down so nothing overflows.
fn log_softmax(values: &[f32], temperature: f32) -> [f32; N_ACTIONS] {
    let max = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut scaled = [0f32; N_ACTIONS];
    for (s, v) in scaled.iter_mut().zip(values) {
        *s = (v - max) / temperature;
    }
    let log_sum = scaled.iter().map(|s| s.exp()).sum::<f32>().ln();
    scaled.map(|s| s - log_sum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ddqn::argmax;
    use crate::run::Preset;

    /// Two different random networks' agents; the first's buffer holds 48 random states.
    fn teachers_and_replay() -> (Vec<QNetwork>, DdqnAgent) {
        let c = Preset::Kerb.hyperparameters().agent;
        let mut agent = DdqnAgent::new(&c, 3).unwrap();
        let other = DdqnAgent::new(&c, 4).unwrap();
        let mut state = crate::ddqn::random_frames(9);
        for i in 0..48 {
            let (s, next) = (state(), state());
            agent
                .remember(&s, i % 12, 0.0, &next, false, false)
                .unwrap();
        }
        agent.end_episode(0).unwrap();
        (vec![agent.online().clone(), other.online().clone()], agent)
    }

    fn lesson<'a>(teachers: &'a [QNetwork], agent: &'a DdqnAgent, updates: u64) -> Lesson<'a> {
        Lesson {
            teachers,
            replay: agent.replay(),
            batch_size: 8,
            shards: 2,
            max_grad_norm: Some(10.0),
            adam_epsilon: 1e-8,
            updates,
            seed: 1,
        }
    }

    /// The share of stored states on which `network`'s greedy action is the teachers' mean's.
    fn agreement(network: &QNetwork, lesson: &Lesson<'_>) -> f64 {
        let targets = lesson.teacher_targets(&UpdateThreads::new(1)).unwrap();
        let indices: Vec<usize> = (0..lesson.replay.len()).collect();
        let q = network
            .q_values(&lesson.states_of(&indices), indices.len())
            .unwrap();
        let same = q
            .chunks_exact(N_ACTIONS)
            .zip(targets.chunks_exact(N_ACTIONS))
            .filter(|(q, t)| argmax(q) == argmax(t))
            .count();
        same as f64 / indices.len() as f64
    }

    #[test]
    fn the_kl_gradient_is_the_difference_of_the_sharpened_distributions() {
        let teacher: Vec<f32> = (0..N_ACTIONS).map(|a| (a as f32 * 0.37).sin()).collect();
        let student: Vec<f32> = (0..N_ACTIONS).map(|a| (a as f32 * 0.91).cos()).collect();
        let (loss, gradient) = kl_of_sharpened(&teacher, &student, 0.5);
        assert!(loss > 0.0);
        for a in 0..N_ACTIONS {
            let (mut up, mut down) = (student.clone(), student.clone());
            up[a] += 1e-3;
            down[a] -= 1e-3;
            let numeric = (kl_of_sharpened(&teacher, &up, 0.5).0
                - kl_of_sharpened(&teacher, &down, 0.5).0)
                / 2e-3;
            assert!(
                (numeric - gradient[a]).abs() < 2e-3,
                "{a}: {numeric} vs {}",
                gradient[a]
            );
        }
        let (same, zero) = kl_of_sharpened(&teacher, &teacher, TEMPERATURE);
        assert!(same.abs() < 1e-6);
        assert!(zero.iter().all(|g| g.abs() < 1e-3));
        // Values a hundred times the temperature apart neither overflow nor vanish.
        let far: Vec<f32> = (0..N_ACTIONS).map(|a| a as f32 * 300.0).collect();
        let (loss, gradient) = kl_of_sharpened(&far, &teacher, TEMPERATURE);
        assert!(loss.is_finite() && gradient.iter().all(|g| g.is_finite()));
    }

    #[test]
    fn a_student_learns_its_teachers_greedy_choices() {
        let (teachers, agent) = teachers_and_replay();
        let lesson = lesson(&teachers, &agent, 300);
        let before = agreement(&teachers[0], &lesson);
        let student = lesson
            .teach(&UpdateThreads::new(1), &CancelToken::new())
            .unwrap()
            .unwrap();
        let after = agreement(&student, &lesson);
        assert!(before < 0.9, "the teachers already agree: {before}");
        assert!(after > before + 0.2, "agreement {before} → {after}");
    }

    #[test]
    fn a_student_is_the_same_bits_on_any_thread_count() {
        let (teachers, agent) = teachers_and_replay();
        let lesson = lesson(&teachers, &agent, 20);
        let taught = |threads| {
            lesson
                .teach(&UpdateThreads::new(threads), &CancelToken::new())
                .unwrap()
                .unwrap()
        };
        let one = taught(1);
        assert_ne!(one.values(), teachers[0].values());
        assert_eq!(one.values(), taught(2).values());
        assert_eq!(one.values(), taught(3).values());
    }

    #[test]
    fn a_cancelled_lesson_teaches_nothing() {
        let (teachers, agent) = teachers_and_replay();
        let cancel = CancelToken::new();
        cancel.cancel();
        let lesson = lesson(&teachers, &agent, 20);
        assert!(
            lesson
                .teach(&UpdateThreads::new(1), &cancel)
                .unwrap()
                .is_none()
        );
    }
}
