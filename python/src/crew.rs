//! A crew: the calling thread and `threads − 1` kept helper threads running one job together.
//! The helpers may start a job before the caller joins in ([`Crew::start`], then
//! [`Crew::join`]), which is what the vector env's `step_async` / `step_wait` are.
//!
//! The vector env hands out a few env steps of 30–300 µs each per call, so what a hand-off
//! costs decides whether two threads are near twice one. A general pool (rayon's, which this
//! replaced) parks the caller while its workers run and lets an idle worker fall asleep within
//! microseconds, so every call paid two wake-ups (the worker's, then the caller's) of tens of
//! microseconds each on this project's VMs. Here the caller works too (its share needs no
//! hand-off at all), helpers poll for a short while after each job before they park (the next
//! call usually comes within that), and the caller polls likewise before it parks to wait for
//! the last helper; both yield the core between polls (see [`spin_until`]).

use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a helper polls for the next job before it parks: longer than the Python side of a
/// typical vector step (a few tens of µs), short enough that an idle vector env holds no core.
const HELPER_SPIN: Duration = Duration::from_micros(200);
/// How long the caller polls for the last helper before it parks: about one env step with a
/// track generation in it.
const CALLER_SPIN: Duration = Duration::from_micros(500);

/// A job: called once on every thread of the crew with the thread's index (the caller's is 0).
pub(crate) type Job = Arc<dyn Fn(usize) + Send + Sync>;

/// What the caller and the helpers share.
struct Shared {
    /// Bumped (under `state`) for every job and for the shutdown; helpers poll it.
    generation: AtomicU64,
    /// Helpers that have not finished the current job.
    running: AtomicUsize,
    state: Mutex<State>,
    /// Wakes parked helpers.
    wake: Condvar,
    /// Wakes a caller parked on the last helper.
    done: Condvar,
}

/// The part of [`Shared`] behind its lock.
struct State {
    job: Option<Job>,
    shutdown: bool,
    /// A helper's share of the current job panicked.
    panicked: bool,
    /// Helpers waiting on `wake` (a job with none needs no notify call).
    parked_helpers: usize,
    /// The caller waits on `done`.
    caller_parked: bool,
}

/// The calling thread and `threads − 1` helpers.
pub(crate) struct Crew {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
    /// The job started and not yet joined.
    started: Option<Job>,
}

impl Crew {
    /// A crew of `threads` threads (the caller and `threads − 1` new ones named `name-i`).
    pub(crate) fn new(threads: usize, name: &str) -> std::io::Result<Crew> {
        let shared = Arc::new(Shared {
            generation: AtomicU64::new(0),
            running: AtomicUsize::new(0),
            state: Mutex::new(State {
                job: None,
                shutdown: false,
                panicked: false,
                parked_helpers: 0,
                caller_parked: false,
            }),
            wake: Condvar::new(),
            done: Condvar::new(),
        });
        let mut crew = Crew {
            shared,
            helpers: Vec::new(),
            started: None,
        };
        for index in 1..threads.max(1) {
            let shared = Arc::clone(&crew.shared);
            // On an error the crew built so far is dropped, which stops its helpers.
            let handle = std::thread::Builder::new()
                .name(format!("{name}-{index}"))
                .spawn(move || help(&shared, index))?;
            crew.helpers.push(handle);
        }
        Ok(crew)
    }

    /// Threads in the crew, the caller's included.
    pub(crate) fn threads(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Hands `job` to the helpers, which start `job(i)` at once, each with its index `i`; the
    /// caller's share, `job(0)`, waits for [`Crew::join`]. A job started before and not joined
    /// is joined first.
    pub(crate) fn start(&mut self, job: Job) {
        self.join();
        if !self.helpers.is_empty() {
            let shared = &*self.shared;
            let mut state = shared.lock();
            state.job = Some(Arc::clone(&job));
            state.panicked = false;
            shared.running.store(self.helpers.len(), Ordering::Relaxed);
            shared.generation.fetch_add(1, Ordering::Release);
            if state.parked_helpers > 0 {
                shared.wake.notify_all();
            }
        }
        self.started = Some(job);
    }

    /// Runs the caller's share (index 0) of the started job, if any, and waits for the
    /// helpers' shares; a panic in any share is raised here after all have returned.
    pub(crate) fn join(&mut self) {
        let Some(job) = self.started.take() else {
            return;
        };
        let mine = catch_unwind(AssertUnwindSafe(|| job(0)));
        let helper_panicked = !self.helpers.is_empty() && self.shared.wait_for_helpers();
        if let Err(panic) = mine {
            resume_unwind(panic);
        }
        assert!(!helper_panicked, "a vector env worker thread panicked");
    }
}

impl Drop for Crew {
    /// Stops and joins the helpers.
    fn drop(&mut self) {
        // A started job may use memory its starter frees after this; it must be over first.
        let _ = catch_unwind(AssertUnwindSafe(|| self.join()));
        {
            let mut state = self.shared.lock();
            state.shutdown = true;
            self.shared.generation.fetch_add(1, Ordering::Release);
            self.shared.wake.notify_all();
        }
        for helper in self.helpers.drain(..) {
            // A helper catches its jobs' panics, so joining cannot fail but for a bug here.
            let _ = helper.join();
        }
    }
}

impl Shared {
    /// The state, also after a panic elsewhere (the state is consistent under the lock).
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The next job after generation `seen` (which it updates), or None at shutdown: polls for
    /// [`HELPER_SPIN`], then parks.
    fn next_job(&self, seen: &mut u64) -> Option<Job> {
        spin_until(HELPER_SPIN, || {
            self.generation.load(Ordering::Acquire) != *seen
        });
        let mut state = self.lock();
        while self.generation.load(Ordering::Acquire) == *seen && !state.shutdown {
            state.parked_helpers += 1;
            state = self
                .wake
                .wait(state)
                .unwrap_or_else(PoisonError::into_inner);
            state.parked_helpers -= 1;
        }
        if state.shutdown {
            return None;
        }
        *seen = self.generation.load(Ordering::Acquire);
        state.job.clone()
    }

    /// A helper is done with the current job; the last one wakes the caller if it parked.
    fn finish(&self, panicked: bool) {
        if panicked {
            self.lock().panicked = true;
        }
        if self.running.fetch_sub(1, Ordering::AcqRel) == 1 {
            let state = self.lock();
            if state.caller_parked {
                self.done.notify_one();
            }
        }
    }

    /// Waits until every helper has finished the current job (polling for [`CALLER_SPIN`],
    /// then parked) and says whether one of them panicked.
    fn wait_for_helpers(&self) -> bool {
        spin_until(CALLER_SPIN, || self.running.load(Ordering::Acquire) == 0);
        let mut state = self.lock();
        while self.running.load(Ordering::Acquire) != 0 {
            state.caller_parked = true;
            state = self
                .done
                .wait(state)
                .unwrap_or_else(PoisonError::into_inner);
        }
        state.caller_parked = false;
        state.job = None;
        state.panicked
    }
}

/// Polls `done` for up to `limit`, yielding the core between polls: on an idle core the yield
/// returns at once (so the wait reacts within a microsecond or so), on a busy one it lets the
/// other threads run, among them perhaps the very thread being waited for (a plain spin there
/// burnt the waiter's time slice while the helper it waited on sat in the same core's queue:
/// 2 threads ran at a fifth of 1 thread's speed on a loaded host).
fn spin_until(limit: Duration, done: impl Fn() -> bool) {
    let start = Instant::now();
    while !done() && start.elapsed() < limit {
        std::thread::yield_now();
    }
}

/// A helper thread's life: each job's share `index`, until the crew is dropped.
fn help(shared: &Shared, index: usize) {
    let mut seen = 0;
    while let Some(job) = shared.next_job(&mut seen) {
        let panicked = catch_unwind(AssertUnwindSafe(|| job(index))).is_err();
        // Dropped before `finish`, so that the caller holds the last reference after its join.
        drop(job);
        shared.finish(panicked);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A job that counts, per thread index, how often it ran.
    fn counting(threads: usize) -> (Job, Arc<Vec<AtomicUsize>>) {
        let calls: Arc<Vec<AtomicUsize>> =
            Arc::new((0..threads).map(|_| AtomicUsize::new(0)).collect());
        let counts = Arc::clone(&calls);
        let job: Job = Arc::new(move |i| {
            counts[i].fetch_add(1, Ordering::Relaxed);
        });
        (job, calls)
    }

    #[test]
    fn every_thread_runs_each_job_once_with_its_index() {
        for threads in 1..=3 {
            let mut crew = Crew::new(threads, "test").unwrap();
            assert_eq!(crew.threads(), threads);
            for _ in 0..1000 {
                let (job, calls) = counting(threads);
                crew.start(job);
                crew.join();
                assert!(calls.iter().all(|c| c.load(Ordering::Relaxed) == 1));
            }
        }
    }

    #[test]
    fn jobs_after_the_helpers_parked_still_run() {
        let mut crew = Crew::new(2, "test").unwrap();
        for _ in 0..3 {
            std::thread::sleep(HELPER_SPIN * 5);
            let (job, calls) = counting(2);
            crew.start(job);
            crew.join();
            assert!(calls.iter().all(|c| c.load(Ordering::Relaxed) == 1));
        }
    }

    #[test]
    fn helpers_run_a_started_job_before_the_caller_joins() {
        let mut crew = Crew::new(2, "test").unwrap();
        let (job, calls) = counting(2);
        crew.start(job);
        let start = Instant::now();
        while calls[1].load(Ordering::Relaxed) == 0 {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "the helper never ran"
            );
            std::thread::yield_now();
        }
        assert_eq!(calls[0].load(Ordering::Relaxed), 0);
        crew.join();
        assert_eq!(calls[0].load(Ordering::Relaxed), 1);
        crew.join(); // nothing started: a no-op
    }

    #[test]
    fn dropping_a_crew_finishes_its_started_job() {
        let (job, calls) = counting(3);
        let mut crew = Crew::new(3, "test").unwrap();
        crew.start(job);
        drop(crew);
        assert!(calls.iter().all(|c| c.load(Ordering::Relaxed) == 1));
    }

    #[test]
    fn a_helper_s_panic_reaches_the_caller_and_the_crew_goes_on() {
        let mut crew = Crew::new(2, "test").unwrap();
        let result = catch_unwind(AssertUnwindSafe(|| {
            crew.start(Arc::new(|i| assert_ne!(i, 1, "helper fails")));
            crew.join();
        }));
        assert!(result.is_err());
        let (job, calls) = counting(2);
        crew.start(job);
        crew.join();
        assert!(calls.iter().all(|c| c.load(Ordering::Relaxed) == 1));
    }
}
