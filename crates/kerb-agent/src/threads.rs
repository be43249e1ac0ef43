//! The helper threads a gradient step shares its work with. They live as long as the agent:
//! spawning a thread for every step cost about 0.2 ms (measured on a 2-vCPU host, against a
//! 5.7 ms shard of the `kerb` preset's batch), and the step waited for it. The calling thread
//! always does the first part itself, so one thread needs no pool at all.
//!
//! Which thread runs a part never changes its result: parts are independent and their results
//! come back in order, so the caller combines them in the same order on any thread count.

use std::sync::Arc;

/// The calling thread plus a pool of `threads − 1` kept helpers (none for one thread).
#[derive(Clone, Debug, Default)]
pub struct UpdateThreads {
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl UpdateThreads {
    /// UpdateThreads for `threads` threads in all, the caller's among them. Falls back to the caller
    /// alone if the system refuses to start the helpers (speed only, never the result).
    pub fn new(threads: usize) -> Self {
        let helpers = threads.saturating_sub(1);
        if helpers == 0 {
            return UpdateThreads::default();
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(helpers)
            .thread_name(|i| format!("kerb-update-{}", i + 1))
            .build();
        match pool {
            Ok(pool) => UpdateThreads {
                pool: Some(Arc::new(pool)),
            },
            Err(e) => {
                tracing::warn!(error = %e, "could not start update helper threads; using one");
                UpdateThreads::default()
            }
        }
    }

    /// Threads in all, the caller's among them.
    pub fn threads(&self) -> usize {
        1 + self
            .pool
            .as_ref()
            .map_or(0, |pool| pool.current_num_threads())
    }

    /// `task` applied to every item, the first on this thread and the rest on the helpers;
    /// the results in the items' order. A panicking task panics here.
    pub fn map<T: Send, R: Send>(&self, items: Vec<T>, task: impl Fn(T) -> R + Sync) -> Vec<R> {
        let mut results: Vec<Option<R>> = items.iter().map(|_| None).collect();
        match &self.pool {
            Some(pool) if items.len() > 1 => pool.in_place_scope(|scope| {
                let task = &task;
                let mut slots = results.iter_mut().zip(items);
                let (first_slot, first) = slots.next().expect("more than one item");
                for (slot, item) in slots {
                    scope.spawn(move |_| *slot = Some(task(item)));
                }
                *first_slot = Some(task(first));
            }),
            _ => {
                for (slot, item) in results.iter_mut().zip(items) {
                    *slot = Some(task(item));
                }
            }
        }
        results
            .into_iter()
            .map(|r| r.expect("every task ran"))
            .collect()
    }
}

/// `slice` cut into at most `parts` consecutive pieces of near-equal length (none empty unless
/// `slice` is).
pub fn split_evenly<T>(slice: &mut [T], parts: usize) -> std::slice::ChunksMut<'_, T> {
    let len = piece_len(slice.len(), parts);
    slice.chunks_mut(len)
}

/// Length of the pieces [`split_evenly`] cuts `len` elements into (the last may be shorter).
fn piece_len(len: usize, parts: usize) -> usize {
    len.div_ceil(parts.max(1)).max(1)
}

/// Every vector of `layers` cut at the same places into up to `parts` groups: group k holds
/// the k-th piece of every vector long enough to have one. Lists of equal layer lengths are
/// cut alike, so their groups pair up piece by piece.
pub fn groups_mut(layers: &mut [Vec<f32>], parts: usize) -> Vec<Vec<&mut [f32]>> {
    let mut groups: Vec<Vec<&mut [f32]>> = (0..parts.max(1)).map(|_| Vec::new()).collect();
    for layer in layers {
        for (group, piece) in groups.iter_mut().zip(split_evenly(layer, parts)) {
            group.push(piece);
        }
    }
    groups
}

/// [`groups_mut`] for reading.
pub fn groups(layers: &[Vec<f32>], parts: usize) -> Vec<Vec<&[f32]>> {
    let mut groups: Vec<Vec<&[f32]>> = (0..parts.max(1)).map(|_| Vec::new()).collect();
    for layer in layers {
        let pieces = layer.chunks(piece_len(layer.len(), parts));
        for (group, piece) in groups.iter_mut().zip(pieces) {
            group.push(piece);
        }
    }
    groups
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_order_on_any_thread_count() {
        for threads in 1..=4 {
            let pool = UpdateThreads::new(threads);
            assert_eq!(pool.threads(), threads);
            let squares = pool.map((0..10u64).collect(), |i| i * i);
            assert_eq!(squares, (0..10u64).map(|i| i * i).collect::<Vec<_>>());
        }
    }

    #[test]
    fn tasks_may_write_what_they_are_handed() {
        let pool = UpdateThreads::new(2);
        let mut data = vec![1.0f32; 7];
        pool.map(split_evenly(&mut data, 2).collect(), |piece| {
            piece.iter_mut().for_each(|x| *x *= 3.0)
        });
        assert_eq!(data, vec![3.0; 7]);
    }

    #[test]
    fn groups_pair_up_piece_by_piece() {
        let mut layers = vec![vec![0.0f32; 5], vec![0.0; 1], vec![0.0; 4]];
        let lens = |g: &Vec<&mut [f32]>| g.iter().map(|p| p.len()).collect::<Vec<_>>();
        let cut = groups_mut(&mut layers, 2);
        assert_eq!(
            cut.iter().map(lens).collect::<Vec<_>>(),
            vec![vec![3, 1, 2], vec![2, 2]]
        );
        let read = layers.clone();
        let read_lens: Vec<Vec<usize>> = groups(&read, 2)
            .iter()
            .map(|g| g.iter().map(|p| p.len()).collect())
            .collect();
        assert_eq!(read_lens, vec![vec![3, 1, 2], vec![2, 2]]);
    }

    #[test]
    fn even_split_covers_the_slice() {
        let mut data: Vec<u32> = (0..7).collect();
        let lens: Vec<usize> = split_evenly(&mut data, 3).map(|c| c.len()).collect();
        assert_eq!(lens, vec![3, 3, 1]);
        let mut empty: [u32; 0] = [];
        assert_eq!(split_evenly(&mut empty, 2).count(), 0);
    }
}
