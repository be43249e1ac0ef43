//! The jobs running in this process, with the lease each runs under and why it was asked to
//! stop. Every access goes through [`RunningJobs`], which treats a poisoned lock as the bug it
//! is: a thread panicked while changing the table, so which jobs run here is no longer known,
//! and reading the table as empty would have the worker claim more jobs than it may run and
//! stop heartbeating the ones it has.

use crate::store::Lease;
use kerb_agent::run::CancelToken;
use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};
use tokio::sync::watch;

/// Why a local run was asked to stop; decides the state it is left in.
#[derive(Clone, Debug, PartialEq)]
pub(super) enum StopReason {
    /// A client cancelled it: `cancelled`.
    User,
    /// The service is shutting down: back to `queued`, to resume later.
    Shutdown,
    /// Another worker holds the lease now: leave the row alone.
    LostLease,
    /// Its events could not be stored: `failed`.
    Store(String),
}

/// One job running here.
pub(super) struct RunningJob {
    pub(super) lease: Lease,
    pub(super) cancel: CancelToken,
    reason: Mutex<Option<StopReason>>,
}

impl RunningJob {
    /// A run under `lease`, not asked to stop.
    pub(super) fn new(lease: Lease) -> RunningJob {
        RunningJob {
            lease,
            cancel: CancelToken::new(),
            reason: Mutex::new(None),
        }
    }

    /// Records the first reason only: a user's cancel wins over a later shutdown.
    pub(super) fn stop(&self, reason: StopReason) {
        let mut slot = lock(&self.reason, "a running job's stop reason");
        if slot.is_none() {
            *slot = Some(reason);
        }
        self.cancel.cancel();
    }

    /// Why it was asked to stop, if it was.
    pub(super) fn reason(&self) -> Option<StopReason> {
        lock(&self.reason, "a running job's stop reason").clone()
    }
}

/// Locks `mutex`, panicking with a message naming `what` when it is poisoned.
fn lock<'a, T>(mutex: &'a Mutex<T>, what: &str) -> MutexGuard<'a, T> {
    mutex.lock().unwrap_or_else(|_| {
        panic!(
            "{what} is poisoned: a thread panicked while changing it, so the scheduler no \
             longer knows which jobs run here; stopping rather than guessing"
        )
    })
}

/// The table of jobs running here, and a count that can be waited on.
pub(super) struct RunningJobs {
    jobs: Mutex<HashMap<String, RunningJob>>,
    count: watch::Sender<usize>,
}

impl RunningJobs {
    /// An empty table.
    pub(super) fn new() -> RunningJobs {
        RunningJobs {
            jobs: Mutex::new(HashMap::new()),
            count: watch::channel(0).0,
        }
    }

    fn table(&self) -> MutexGuard<'_, HashMap<String, RunningJob>> {
        lock(&self.jobs, "the scheduler's table of running jobs")
    }

    /// The ids of the jobs running here.
    pub(super) fn ids(&self) -> Vec<String> {
        self.table().keys().cloned().collect()
    }

    /// How many jobs run here.
    pub(super) fn len(&self) -> usize {
        self.table().len()
    }

    /// Whether job `id` runs here.
    pub(super) fn contains(&self, id: &str) -> bool {
        self.table().contains_key(id)
    }

    /// The jobs with the leases they run under.
    pub(super) fn leases(&self) -> Vec<(String, Lease)> {
        (self.table().iter())
            .map(|(id, job)| (id.clone(), job.lease.clone()))
            .collect()
    }

    /// Adds a job that starts running.
    pub(super) fn insert(&self, id: &str, job: RunningJob) {
        let mut table = self.table();
        table.insert(id.to_string(), job);
        self.count.send_replace(table.len());
    }

    /// Drops a job whose run ended.
    pub(super) fn remove(&self, id: &str) -> Option<RunningJob> {
        let mut table = self.table();
        let job = table.remove(id);
        self.count.send_replace(table.len());
        job
    }

    /// Asks job `id`'s run to stop, if it runs here.
    pub(super) fn stop(&self, id: &str, reason: StopReason) {
        if let Some(job) = self.table().get(id) {
            job.stop(reason);
        }
    }

    /// Asks every run here to stop.
    pub(super) fn stop_all(&self, reason: StopReason) {
        for job in self.table().values() {
            job.stop(reason.clone());
        }
    }

    /// Why job `id`'s run was asked to stop; `None` when it was not, or does not run here.
    pub(super) fn reason(&self, id: &str) -> Option<StopReason> {
        self.table().get(id).and_then(RunningJob::reason)
    }

    /// Whether job `id` is being stopped (or has stopped running here already).
    pub(super) fn is_stopping(&self, id: &str) -> bool {
        self.table()
            .get(id)
            .is_none_or(|job| job.reason().is_some())
    }

    /// The count of running jobs, to wait on.
    pub(super) fn watch(&self) -> watch::Receiver<usize> {
        self.count.subscribe()
    }

    /// Poisons the table, as a bug would: a thread panics while it holds the lock.
    #[cfg(test)]
    pub(super) fn poison(&self) {
        let result = std::thread::scope(|scope| {
            scope
                .spawn(|| {
                    let _held = self.jobs.lock().unwrap();
                    panic!("a bug while the table is held");
                })
                .join()
        });
        assert!(result.is_err(), "the holder panicked");
        assert!(self.jobs.is_poisoned());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::panic::{AssertUnwindSafe, catch_unwind};

    fn lease() -> Lease {
        Lease {
            owner: "w".into(),
            epoch: 1,
        }
    }

    #[test]
    fn the_first_stop_reason_wins() {
        let job = RunningJob::new(lease());
        job.stop(StopReason::User);
        job.stop(StopReason::Shutdown);
        assert_eq!(job.reason(), Some(StopReason::User));
        assert!(job.cancel.is_cancelled());
    }

    #[test]
    fn the_count_follows_the_table() {
        let running = RunningJobs::new();
        let count = running.watch();
        running.insert("a", RunningJob::new(lease()));
        running.insert("b", RunningJob::new(lease()));
        assert_eq!(*count.borrow(), 2);
        assert!(running.remove("a").is_some());
        assert!(running.remove("a").is_none());
        assert_eq!((*count.borrow(), running.ids()), (1, vec!["b".to_string()]));
        assert!(!running.is_stopping("b"));
        running.stop("b", StopReason::LostLease);
        assert_eq!(running.reason("b"), Some(StopReason::LostLease));
        assert!(running.is_stopping("b") && running.is_stopping("gone"));
    }

    fn panic_text(panic: Box<dyn std::any::Any + Send>) -> String {
        panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    }

    #[test]
    fn a_poisoned_table_fails_loudly_instead_of_reading_as_empty() {
        let running = RunningJobs::new();
        running.insert("a", RunningJob::new(lease()));
        running.poison();
        type Read = Box<dyn Fn(&RunningJobs)>;
        let reads: [(&str, Read); 4] = [
            (
                "ids",
                Box::new(|r| {
                    r.ids();
                }),
            ),
            (
                "len",
                Box::new(|r| {
                    r.len();
                }),
            ),
            (
                "leases",
                Box::new(|r| {
                    r.leases();
                }),
            ),
            (
                "is_stopping",
                Box::new(|r| {
                    r.is_stopping("a");
                }),
            ),
        ];
        for (name, read) in reads {
            let panic = catch_unwind(AssertUnwindSafe(|| read(&running)))
                .expect_err(&format!("{name} panics on a poisoned table"));
            let message = panic_text(panic);
            assert!(
                message.contains("table of running jobs is poisoned"),
                "{name}: {message}"
            );
        }
    }
}
