//! Adam with a state that checkpoints can save and restore, and global gradient-norm clipping.
//!
//! candle's `AdamW` keeps its moments private (a resumed run would restart them) and defaults to
//! weight decay 0.01, so the optimizer is written here: the PyTorch `Adam` formula
//! θ ← θ − lr · m̂ / (√v̂ + ε) with bias-corrected moments and a configurable ε (Keras uses
//! 1e-7, PyTorch 1e-8).

use crate::threads::{UpdateThreads, groups, groups_mut};
use kerb_env::simd_fast;

/// Adam's hyperparameters and state: first and second moments per parameter, and the step count.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// Step size.
    pub learning_rate: f64,
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// Added to √v̂.
    pub epsilon: f64,
    step: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    /// A fresh optimizer (zero moments, step 0) for parameters of the given lengths.
    pub fn new(learning_rate: f64, epsilon: f64, param_lens: &[usize]) -> Self {
        let zeros = || param_lens.iter().map(|&n| vec![0.0; n]).collect();
        Adam {
            learning_rate,
            beta1: 0.9,
            beta2: 0.999,
            epsilon,
            step: 0,
            m: zeros(),
            v: zeros(),
        }
    }

    /// Restores a saved state; the moment lists must match the parameters they will update.
    pub fn with_state(mut self, step: u64, m: Vec<Vec<f32>>, v: Vec<Vec<f32>>) -> Option<Self> {
        let same = |a: &[Vec<f32>], b: &[Vec<f32>]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.len() == y.len())
        };
        if !same(&m, &self.m) || !same(&v, &self.v) {
            return None;
        }
        self.step = step;
        self.m = m;
        self.v = v;
        Some(self)
    }

    /// Steps taken so far (the bias-correction exponent).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// First moments, one list per parameter.
    pub fn first_moments(&self) -> &[Vec<f32>] {
        &self.m
    }

    /// Second moments, one list per parameter.
    pub fn second_moments(&self) -> &[Vec<f32>] {
        &self.v
    }

    /// One update of `params` with `grads` (same shapes as at construction).
    pub fn step(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>]) {
        self.step_on(&UpdateThreads::default(), params, grads);
    }

    /// [`Adam::step`] with the parameters cut into one group per thread of `pool`. Each
    /// element's update reads only its own gradient and moments, so the result is the same on
    /// any thread count.
    pub fn step_on(&mut self, pool: &UpdateThreads, params: &mut [Vec<f32>], grads: &[Vec<f32>]) {
        let rule = self.next_rule();
        let threads = pool.threads();
        let work: Vec<_> = groups_mut(params, threads)
            .into_iter()
            .zip(groups(grads, threads))
            .zip(
                groups_mut(&mut self.m, threads)
                    .into_iter()
                    .zip(groups_mut(&mut self.v, threads)),
            )
            .collect();
        pool.map(work, |((p, g), (m, v))| {
            for (((p, g), m), v) in p.into_iter().zip(g).zip(m).zip(v) {
                rule.apply(p, g, m, v);
            }
        });
    }

    /// Counts the step and returns its coefficients.
    fn next_rule(&mut self) -> AdamRule {
        self.step += 1;
        let t = self.step as i32;
        let correction1 = 1.0 - self.beta1.powi(t);
        let correction2 = 1.0 - self.beta2.powi(t);
        AdamRule {
            step_size: (self.learning_rate / correction1) as f32,
            inv_sqrt_c2: (1.0 / correction2.sqrt()) as f32,
            b1: self.beta1 as f32,
            b2: self.beta2 as f32,
            eps: self.epsilon as f32,
        }
    }
}

/// One step's coefficients, in the f32 the elements are updated in.
#[derive(Clone, Copy)]
struct AdamRule {
    step_size: f32,
    inv_sqrt_c2: f32,
    b1: f32,
    b2: f32,
    eps: f32,
}

impl AdamRule {
    /// Updates a run of parameters and their moments from their gradients.
    fn apply(self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let AdamRule {
            step_size,
            inv_sqrt_c2,
            b1,
            b2,
            eps,
        } = self;
        simd_fast(
            #[inline(always)]
            || {
                for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = flush_subnormal(b1 * *m + (1.0 - b1) * g);
                    *v = flush_subnormal(b2 * *v + (1.0 - b2) * g * g);
                    *p -= step_size * *m / (v.sqrt() * inv_sqrt_c2 + eps);
                }
            },
        );
    }
}

/// Zero for a subnormal moment. The moments of a weight whose gradient stays zero (a dead
/// ReLU unit, a filter that never wins a pooling window) decay geometrically, and once
/// subnormal every operation on them takes a slow microcode path: in a long run that made the
/// Adam step a quarter of the whole training loop. TensorFlow (the seed code's Keras) flushes
/// subnormals to zero on CPU for the same reason; values under 1.2e-38 change no update.
#[inline(always)]
fn flush_subnormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE { 0.0 } else { x }
}

/// Scales `grads` so their global L2 norm is at most `max_norm` (PyTorch's
/// `clip_grad_norm_`, with its 1e-6 guard); returns the norm before clipping, or `None` where
/// a quick bound showed it under `max_norm`, so that nothing was scaled.
///
/// The norm that decides is the sum of squares taken element by element in order, in f64, as
/// every recorded run took it; that sum is a chain of dependent additions (97,596 for the
/// `kerb` preset, 0.16 ms where the lane sum took 0.03 on one slow 2-vCPU sitting, on the
/// caller's thread while the update's helpers wait).
/// Most steps are not clipped, and for those the ordered sum's value is never used, so a sum
/// in independent vector lanes settles them first: both sums are within n·2⁻⁵³ of the exact
/// one (relative, n terms, all positive), so a lane sum under the limit by a relative margin
/// of 1e-6 puts the ordered one under it too. Only near or over the limit (or on a NaN) is
/// the ordered sum taken, so the result is the same bits as the ordered sum's every time.
pub fn clip_grad_norm(grads: &mut [Vec<f32>], max_norm: f64) -> Option<f64> {
    const MARGIN: f64 = 1e-6;
    let limit = max_norm * (1.0 - MARGIN);
    if lane_sum_of_squares(grads) * (1.0 + MARGIN) < limit * limit {
        return None;
    }
    Some(clip_by_ordered_norm(grads, max_norm))
}

/// The clip as every recorded run made it, the ordered sum's norm deciding; returns that norm.
fn clip_by_ordered_norm(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let norm = grads
        .iter()
        .flatten()
        .map(|&g| g as f64 * g as f64)
        .sum::<f64>()
        .sqrt();
    if norm > max_norm {
        let scale = (max_norm / (norm + 1e-6)) as f32;
        grads.iter_mut().flatten().for_each(|g| *g *= scale);
    }
    norm
}

/// The sum of the squares of `grads` in f64, added in 16 independent lanes (fast, but in
/// another order than one element after another, so not the same bits).
fn lane_sum_of_squares(grads: &[Vec<f32>]) -> f64 {
    const LANES: usize = 16;
    simd_fast(
        #[inline(always)]
        || {
            let mut lanes = [0.0f64; LANES];
            for layer in grads {
                let blocks = layer.chunks_exact(LANES);
                let rest = blocks.remainder();
                for block in blocks {
                    for (lane, &g) in lanes.iter_mut().zip(block) {
                        *lane += g as f64 * g as f64;
                    }
                }
                for (lane, &g) in lanes.iter_mut().zip(rest) {
                    *lane += g as f64 * g as f64;
                }
            }
            lanes.iter().sum()
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_adam_steps_match_the_hand_computed_values() {
        // Step 1: m = 0.05, v = 0.00025, m̂ = 0.5, v̂ = 0.25 → θ = 1 − 0.1·0.5/0.5 = 0.9.
        // Step 2 (g = −1): m = −0.055, v = 0.00124975, m̂ = −0.2894737, √v̂ = 0.7906880
        // → θ = 0.9 + 0.1·0.2894737/0.7906880 = 0.9366104.
        let mut adam = Adam::new(0.1, 1e-8, &[1]);
        let mut p = vec![vec![1.0f32]];
        adam.step(&mut p, &[vec![0.5]]);
        assert!((p[0][0] - 0.9).abs() < 1e-6, "{}", p[0][0]);
        adam.step(&mut p, &[vec![-1.0]]);
        assert!((p[0][0] - 0.936_610_4).abs() < 1e-6, "{}", p[0][0]);
        assert_eq!(adam.step_count(), 2);
        assert!((adam.first_moments()[0][0] + 0.055).abs() < 1e-7);
    }

    #[test]
    fn a_step_cut_across_threads_is_the_one_thread_step() {
        let lens = [5, 1, 300];
        let values = |k: f32| -> Vec<Vec<f32>> {
            lens.iter()
                .map(|&n| (0..n).map(|i| ((i as f32 + k) * 0.37).sin()).collect())
                .collect()
        };
        let run = |pool: &UpdateThreads| {
            let mut adam = Adam::new(1e-3, 1e-8, &lens);
            let mut params = values(0.0);
            for k in 1..4 {
                adam.step_on(pool, &mut params, &values(k as f32));
            }
            (adam, params)
        };
        let one = run(&UpdateThreads::default());
        for threads in [2, 3] {
            assert_eq!(one, run(&UpdateThreads::new(threads)));
        }
    }

    #[test]
    fn restored_state_continues_identically() {
        let grads = [vec![0.3f32, -0.2], vec![1.0]];
        let mut a = Adam::new(1e-3, 1e-7, &[2, 1]);
        let mut pa = vec![vec![0.1f32, 0.2], vec![0.3]];
        a.step(&mut pa, &grads);
        let b = Adam::new(1e-3, 1e-7, &[2, 1]);
        let mut b = b
            .with_state(1, a.first_moments().to_vec(), a.second_moments().to_vec())
            .unwrap();
        let mut pb = pa.clone();
        a.step(&mut pa, &grads);
        b.step(&mut pb, &grads);
        assert_eq!(pa, pb);
        assert!(
            Adam::new(1e-3, 1e-7, &[2])
                .with_state(1, vec![], vec![])
                .is_none()
        );
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let mut g = vec![vec![3.0f32], vec![4.0]];
        assert_eq!(clip_grad_norm(&mut g, 1.0), Some(5.0));
        assert!((g[0][0] - 0.6).abs() < 1e-6 && (g[1][0] - 0.8).abs() < 1e-6);
        let mut small = vec![vec![0.3f32]];
        assert_eq!(clip_grad_norm(&mut small, 1.0), None);
        assert_eq!(small[0][0], 0.3);
    }

    #[test]
    fn the_quick_bound_never_changes_a_clip() {
        // Layers of the `kerb` preset's sizes, scaled so their norm lands below, at, just
        // around and above the limit; the lane sum and the ordered one differ in their last
        // bits here, and the result must not.
        let lens = [294, 6, 1_152, 12, 93_312, 216, 2_592, 12];
        let base: Vec<Vec<f32>> = lens
            .iter()
            .enumerate()
            .map(|(k, &n)| {
                (0..n)
                    .map(|i| ((i * 7 + k) as f32 * 0.618).sin() * 1e-2)
                    .collect()
            })
            .collect();
        let base_norm = base
            .iter()
            .flatten()
            .map(|&g| (g as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        let mut quick_paths = 0;
        for target in [
            1.0,
            5.0,
            9.9999,
            9.99999999,
            10.0,
            10.00000001,
            10.0001,
            20.0,
        ] {
            let scale = (target / base_norm) as f32;
            let grads: Vec<Vec<f32>> = base
                .iter()
                .map(|l| l.iter().map(|g| g * scale).collect())
                .collect();
            let (mut quick, mut ordered) = (grads.clone(), grads);
            quick_paths += clip_grad_norm(&mut quick, 10.0).is_none() as usize;
            clip_by_ordered_norm(&mut ordered, 10.0);
            assert_eq!(quick, ordered, "norm {target}");
        }
        assert!(
            quick_paths >= 3,
            "the bound settled only {quick_paths} cases"
        );
        let mut bad = vec![vec![f32::NAN, 1.0]];
        assert!(clip_grad_norm(&mut bad, 10.0).is_some_and(f64::is_nan));
    }
}
