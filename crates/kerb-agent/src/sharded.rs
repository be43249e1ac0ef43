//! A batch's loss gradient computed in fixed shards, so that a run's bits never depend on its
//! thread count: the batch is cut into `update_shards` consecutive shards (a number in the
//! config, not the thread count), each shard's gradient is computed on its own, on whichever
//! thread, and the shards' results are summed element by element in shard order.

use crate::replay::Batch;
use crate::threads::{UpdateThreads, groups, groups_mut};
use std::ops::Range;

/// A loss and its parameter gradients, in [`crate::network::PARAM_NAMES`] order.
pub type LossGradient = (f32, Vec<Vec<f32>>);

/// One shard's transitions: its rows of a drawn batch, their states still to be filled in.
pub struct Shard<'a> {
    /// The shard's rows of the batch.
    pub rows: Range<usize>,
    /// Buffer positions of the shard's transitions.
    pub indices: &'a [usize],
    /// Room for their states.
    pub states: &'a mut [u8],
    /// Room for their next states.
    pub next_states: &'a mut [u8],
    /// Actions taken.
    pub actions: &'a [usize],
    /// n-step discounted rewards.
    pub returns: &'a [f32],
    /// Bootstrap factors.
    pub discounts: &'a [f32],
    /// The whole batch's size (the loss is normalised by it).
    pub batch_len: usize,
}

/// `batch` rows split into `shards` consecutive ranges, the first ones one row longer when
/// the split is uneven; never an empty range (a batch smaller than the shard count gives
/// one row per shard).
pub fn shard_ranges(batch: usize, shards: usize) -> Vec<Range<usize>> {
    let shards = shards.clamp(1, batch.max(1));
    let (base, extra) = (batch / shards, batch % shards);
    let mut start = 0;
    (0..shards)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// `batch` cut into the shards of `ranges`, each with its rows of states of `state_len` bytes.
pub fn split<'a>(
    batch: &'a mut Batch,
    ranges: &[Range<usize>],
    state_len: usize,
) -> Vec<Shard<'a>> {
    let Batch {
        len,
        indices,
        states,
        actions,
        returns,
        discounts,
        next_states,
    } = batch;
    let states = cut(states, ranges, state_len);
    let next_states = cut(next_states, ranges, state_len);
    ranges
        .iter()
        .zip(states.into_iter().zip(next_states))
        .map(|(rows, (states, next_states))| Shard {
            rows: rows.clone(),
            indices: &indices[rows.clone()],
            states,
            next_states,
            actions: &actions[rows.clone()],
            returns: &returns[rows.clone()],
            discounts: &discounts[rows.clone()],
            batch_len: *len,
        })
        .collect()
}

/// The batch's loss and gradient: `gradient` of each shard (a [`Shard`] of a drawn batch, or
/// any other piece of one), run on `pool` (the caller's thread among them), the losses and
/// gradients summed in shard order.
pub fn loss_gradient<S: Send, E: Send>(
    pool: &UpdateThreads,
    shards: Vec<S>,
    gradient: impl Fn(S) -> Result<LossGradient, E> + Sync,
) -> Result<LossGradient, E> {
    let parts = pool.map(shards, gradient);
    let mut parts = parts
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?
        .into_iter();
    let (mut loss, mut grads) = parts.next().expect("at least one shard");
    let (losses, rest): (Vec<f32>, Vec<Vec<Vec<f32>>>) = parts.unzip();
    for shard_loss in losses {
        loss += shard_loss;
    }
    add_in_order(pool, &mut grads, &rest);
    Ok((loss, grads))
}

/// `total` += each of `parts` in turn, element by element (so every element sums in shard
/// order whichever thread adds it); the layers are cut into one group per thread.
fn add_in_order(pool: &UpdateThreads, total: &mut [Vec<f32>], parts: &[Vec<Vec<f32>>]) {
    if parts.is_empty() {
        return;
    }
    let threads = pool.threads();
    let mut part_groups: Vec<_> = parts
        .iter()
        .map(|p| groups(p, threads).into_iter())
        .collect();
    let work: Vec<_> = groups_mut(total, threads)
        .into_iter()
        .map(|group| {
            let matching: Vec<_> = part_groups.iter_mut().map(|g| g.next()).collect();
            (group, matching)
        })
        .collect();
    pool.map(work, |(mut group, matching)| {
        for part in matching.into_iter().flatten() {
            for (total, piece) in group.iter_mut().zip(&part) {
                total.iter_mut().zip(*piece).for_each(|(t, p)| *t += p);
            }
        }
    });
}

/// `bytes` cut into the shards' consecutive rows of `row_len` bytes each.
fn cut<'a>(mut bytes: &'a mut [u8], ranges: &[Range<usize>], row_len: usize) -> Vec<&'a mut [u8]> {
    ranges
        .iter()
        .map(|range| {
            let (rows, rest) = std::mem::take(&mut bytes).split_at_mut(range.len() * row_len);
            bytes = rest;
            rows
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_batch_in_order() {
        assert_eq!(shard_ranges(32, 2), vec![0..16, 16..32]);
        assert_eq!(shard_ranges(5, 2), vec![0..3, 3..5]);
        assert_eq!(shard_ranges(7, 1), vec![0..7]);
        assert_eq!(shard_ranges(2, 4), vec![0..1, 1..2]);
    }

    /// A batch of `len` rows of 2-byte states, each row's bytes its index.
    fn batch(len: usize) -> Batch {
        let rows: Vec<u8> = (0..len as u8).flat_map(|i| [i, i]).collect();
        Batch {
            len,
            indices: (0..len).collect(),
            states: rows.clone(),
            actions: (0..len).collect(),
            returns: vec![0.0; len],
            discounts: vec![1.0; len],
            next_states: rows,
        }
    }

    #[test]
    fn each_shard_holds_its_own_rows() {
        let mut b = batch(5);
        let shards = split(&mut b, &shard_ranges(5, 2), 2);
        assert_eq!(shards.len(), 2);
        assert_eq!(shards[1].rows, 3..5);
        assert_eq!(shards[1].indices, &[3, 4]);
        assert_eq!(shards[1].states, &[3, 3, 4, 4]);
        assert_eq!(shards[1].next_states, &[3, 3, 4, 4]);
        assert_eq!(shards[0].actions, &[0, 1, 2]);
        assert!(shards.iter().all(|s| s.batch_len == 5));
    }

    #[test]
    fn shard_sums_come_out_in_shard_order_on_any_thread_count() {
        // Values whose float sum depends on the order they are added in.
        let part = |rows: &Range<usize>| -> LossGradient {
            let scale = [1e8f32, 1.0, -1e8, 3.5][rows.start % 4];
            (scale, vec![vec![scale; 7], vec![scale * 0.5; 3]])
        };
        let sum = |threads: usize| {
            let mut b = batch(4);
            let shards = split(&mut b, &shard_ranges(4, 4), 2);
            let pool = UpdateThreads::new(threads);
            loss_gradient::<_, ()>(&pool, shards, |shard| Ok(part(&shard.rows))).unwrap()
        };
        let in_order = {
            let (mut loss, mut grads) = part(&(0..1));
            for start in 1..4 {
                let (l, g) = part(&(start..start + 1));
                loss += l;
                for (total, piece) in grads.iter_mut().zip(&g) {
                    total.iter_mut().zip(piece).for_each(|(t, p)| *t += p);
                }
            }
            (loss, grads)
        };
        for threads in 1..=3 {
            assert_eq!(sum(threads), in_order, "{threads} threads");
        }
    }

    #[test]
    fn a_failing_shard_fails_the_batch() {
        let mut b = batch(4);
        let shards = split(&mut b, &shard_ranges(4, 2), 2);
        let result = loss_gradient(&UpdateThreads::new(2), shards, |shard| {
            if shard.rows.start == 2 {
                Err("shard 2")
            } else {
                Ok((0.0, vec![vec![0.0]]))
            }
        });
        assert_eq!(result, Err("shard 2"));
    }
}
