//! `kerb_racing._kerb_racing.VecEnv`: N CarRacing envs stepped together by a [`Crew`] (the
//! calling thread and kept helpers) with the GIL released, each drawing its frame straight into
//! its row of one NumPy array. `kerb_racing.CarRacingVec` (the `gymnasium.vector.VectorEnv`)
//! wraps it. A step can also be split like Gymnasium's `AsyncVectorEnv`'s: `step_async` hands
//! it to the helpers and returns, `step_wait` joins in and collects it.
//!
//! Everything a call does outside the envs runs on one thread and so bounds what threads can
//! gain at small batches (Amdahl): the result arrays are left unzeroed (every byte is drawn),
//! and `info` is built here in Gymnasium's vector layout at once rather than from raw arrays in
//! Python.

use crate::action::{ActionKind, checked_controls, checked_index};
use crate::crew::{Crew, Job};
use crate::error::BindingError;
use crate::frames::{draw_observation, frame_from, unfilled_batch_array};
use crate::options::env_options;
use kerb_env::{Action, CarRacing, FRAME_BYTES, StepInfo};
use numpy::{Element, PyArray1, PyArray4, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

/// Gymnasium 1.x's autoreset modes that the vector env supports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Autoreset {
    /// The step after an episode ends resets that env and ignores its action.
    NextStep,
    /// An episode's last step resets at once; its last observation goes into `info`.
    SameStep,
}

/// One env and whether its episode ended on the previous step.
struct Slot {
    env: CarRacing,
    ended: bool,
}

/// One env's share of a step.
#[derive(Clone, Debug, Default)]
struct Outcome {
    reward: f64,
    terminated: bool,
    truncated: bool,
    /// False when this step was a `NextStep` reset (the action was ignored).
    stepped: bool,
    info: StepInfo,
    /// Under `SameStep`, the last observation of an episode that ended on this step.
    final_frame: Option<Vec<u8>>,
}

impl Outcome {
    /// The episode ended on this step.
    fn ended(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// What a call does to each env.
enum Work {
    /// `reset`: env i with `seeds[i]`.
    Reset {
        seeds: Vec<Option<u64>>,
        randomize: bool,
    },
    /// `step`: env i with `actions[i]`.
    Step {
        actions: Vec<Action>,
        autoreset: Autoreset,
    },
}

/// One reset or step, shared by the crew's threads: each claims envs one at a time, steps the
/// env and draws its frame into its row of the observation array.
struct Call {
    slots: Arc<[Mutex<Slot>]>,
    work: Work,
    /// Env i has been taken by a thread.
    claimed: Box<[AtomicBool]>,
    outcomes: Box<[Mutex<Outcome>]>,
    frames: Frames,
}

/// The observation array's rows, as the threads of a call write them.
struct Frames(*mut u8);

// SAFETY: each row is written by the one thread that claimed its env (`Call::share`), and the
// array is kept alive, and out of Python's reach, until the call is joined (`VecEnv::start`).
unsafe impl Send for Frames {}
// SAFETY: as above.
unsafe impl Sync for Frames {}

/// What `step` returns, as `gymnasium.vector.VectorEnv.step` does: observations, rewards,
/// terminations, truncations and `info` in Gymnasium's vector layout.
type StepResult<'py> = (
    Bound<'py, PyArray4<u8>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

/// N CarRacing envs.
#[pyclass(module = "kerb_racing._kerb_racing", name = "VecEnv")]
pub struct VecEnv {
    /// The envs, each behind its own lock: a call's threads lock the envs they claim.
    slots: Arc<[Mutex<Slot>]>,
    kind: ActionKind,
    autoreset: Autoreset,
    /// The threads that step the envs, the caller's among them.
    crew: Crew,
    reset_done: bool,
    /// A step `step_async` started and `step_wait` has not collected: its call and the array
    /// it draws into.
    pending: Option<(Arc<Call>, Py<PyArray4<u8>>)>,
}

#[pymethods]
impl VecEnv {
    /// Builds `num_envs` envs stepped on `num_threads` threads (the calling thread and
    /// `num_threads − 1` kept helpers); `autoreset` is `"next_step"` or `"same_step"`.
    #[new]
    #[pyo3(signature = (num_envs, continuous, lap_rule, lap_complete_percent, max_episode_steps, num_threads, autoreset, domain_randomize))]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments, passed one to one.
    fn new(
        num_envs: usize,
        continuous: bool,
        lap_rule: &str,
        lap_complete_percent: f64,
        max_episode_steps: Option<u32>,
        num_threads: usize,
        autoreset: &str,
        domain_randomize: bool,
    ) -> Result<Self, BindingError> {
        let options = env_options(
            lap_rule,
            lap_complete_percent,
            max_episode_steps,
            domain_randomize,
        )?;
        if num_envs == 0 {
            return Err(BindingError::Option("num_envs must be at least 1".into()));
        }
        let autoreset = match autoreset {
            "next_step" => Autoreset::NextStep,
            "same_step" => Autoreset::SameStep,
            other => {
                return Err(BindingError::Option(format!(
                    "autoreset_mode must be NEXT_STEP or SAME_STEP, got {other}"
                )));
            }
        };
        Ok(VecEnv {
            slots: (0..num_envs)
                .map(|_| {
                    Mutex::new(Slot {
                        env: CarRacing::new(options.clone()),
                        ended: false,
                    })
                })
                .collect(),
            kind: ActionKind::from_continuous(continuous),
            autoreset,
            crew: crew(num_threads)?,
            reset_done: false,
            pending: None,
        })
    }

    /// Resets every env, env i with `seeds[i]` (None: the next track of its own stream; under
    /// domain randomisation with new colours unless `randomize` is false), and returns the
    /// (N, 96, 96, 3) observations.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
        randomize: bool,
    ) -> Result<Bound<'py, PyArray4<u8>>, BindingError> {
        if seeds.len() != self.slots.len() {
            return Err(BindingError::Option(format!(
                "reset got {} seeds for {} envs",
                seeds.len(),
                self.slots.len()
            )));
        }
        self.idle()?;
        let (_, observations) = self.start(py, Work::Reset { seeds, randomize });
        self.join(py);
        self.reset_done = true;
        Ok(observations)
    }

    /// Steps every env with its row of `actions` (continuous: float64 (N, 3); discrete:
    /// int64 (N,)). Every action is checked before any env moves.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> Result<StepResult<'py>, PyErr> {
        let (call, observations) = self.start_step(py, actions)?;
        self.join(py);
        self.collect(py, &call, observations)
    }

    /// Checks `actions` as `step` does and starts the step on the helper threads; returns at
    /// once. The calling thread joins in at `step_wait`, which returns what `step` would have.
    fn step_async(&mut self, py: Python<'_>, actions: &Bound<'_, PyAny>) -> PyResult<()> {
        let (call, observations) = self.start_step(py, actions)?;
        self.pending = Some((call, observations.unbind()));
        Ok(())
    }

    /// Finishes the step `step_async` started (stepping envs on this thread too) and returns
    /// it as `step` does.
    fn step_wait<'py>(&mut self, py: Python<'py>) -> Result<StepResult<'py>, PyErr> {
        let (call, observations) = self.pending.take().ok_or(BindingError::NoStepPending)?;
        self.join(py);
        self.collect(py, &call, observations.into_bound(py))
    }

    /// Threads stepping the envs, the calling thread's included.
    #[getter]
    fn num_threads(&self) -> usize {
        self.crew.threads()
    }

    /// Number of envs.
    fn __len__(&self) -> usize {
        self.slots.len()
    }

    /// Whether a `step_async` waits for its `step_wait`.
    #[getter]
    fn step_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Refuses pickling with the reason (the state lives in Rust and cannot be rebuilt).
    fn __reduce__(&self) -> PyResult<()> {
        Err(pyo3::exceptions::PyTypeError::new_err(
            "a kerb_racing vector env cannot be pickled or copied: its physics state lives in \
             Rust; make a new one with the same arguments and reset it with the same seed",
        ))
    }
}

impl VecEnv {
    /// Refuses a call while a `step_async` is pending.
    fn idle(&self) -> Result<(), BindingError> {
        match self.pending {
            Some(_) => Err(BindingError::StepPending),
            None => Ok(()),
        }
    }

    /// Checks the env state and `actions`, then starts a step.
    fn start_step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> Result<(Arc<Call>, Bound<'py, PyArray4<u8>>), PyErr> {
        self.idle()?;
        if !self.reset_done {
            return Err(BindingError::NotReset.into());
        }
        let work = Work::Step {
            actions: self.actions(actions)?,
            autoreset: self.autoreset,
        };
        Ok(self.start(py, work))
    }

    /// Starts `work` on the crew's helpers, drawing into a new (N, 96, 96, 3) array; the
    /// array must not reach Python before [`VecEnv::join`].
    fn start<'py>(&mut self, py: Python<'py>, work: Work) -> (Arc<Call>, Bound<'py, PyArray4<u8>>) {
        let n = self.slots.len();
        let observations = unfilled_batch_array(py, n);
        let call = Arc::new(Call {
            slots: Arc::clone(&self.slots),
            work,
            claimed: (0..n).map(|_| AtomicBool::new(false)).collect(),
            outcomes: (0..n).map(|_| Mutex::default()).collect(),
            frames: Frames(observations.data()),
        });
        let threads = self.crew.threads();
        let shared = Arc::clone(&call);
        let job: Job = Arc::new(move |thread| shared.share(thread, threads));
        self.crew.start(job);
        (call, observations)
    }

    /// Runs the calling thread's share of the started call, with the GIL released, and waits
    /// for the helpers'.
    fn join(&mut self, py: Python<'_>) {
        let crew = &mut self.crew;
        py.detach(|| crew.join());
    }

    /// A joined step's result.
    fn collect<'py>(
        &self,
        py: Python<'py>,
        call: &Call,
        observations: Bound<'py, PyArray4<u8>>,
    ) -> Result<StepResult<'py>, PyErr> {
        let outcomes: Vec<Outcome> = call
            .outcomes
            .iter()
            .map(|o| std::mem::take(&mut *lock(o)))
            .collect();
        Ok((
            observations,
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.reward)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.terminated)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.truncated)),
            self.infos(py, &outcomes)?,
        ))
    }

    /// `info` in Gymnasium's vector layout, as its `SyncVectorEnv` builds it from the single
    /// envs' infos.
    fn infos<'py>(&self, py: Python<'py>, outcomes: &[Outcome]) -> PyResult<Bound<'py, PyDict>> {
        match self.autoreset {
            // An env that was reset instead of stepped reports the reset's (empty) info.
            Autoreset::NextStep => step_infos(py, outcomes, |o| o.stepped),
            // An env that ended reports the reset's info; its last step's info and observation
            // go under `final_info` and `final_obs`.
            Autoreset::SameStep => {
                let infos = step_infos(py, outcomes, |o| !o.ended())?;
                let ended: Vec<bool> = outcomes.iter().map(Outcome::ended).collect();
                if ended.contains(&true) {
                    infos.set_item("final_obs", final_observations(py, outcomes)?)?;
                    infos.set_item("_final_obs", PyArray1::from_slice(py, &ended))?;
                    infos.set_item("final_info", step_infos(py, outcomes, Outcome::ended)?)?;
                    infos.set_item("_final_info", PyArray1::from_slice(py, &ended))?;
                }
                Ok(infos)
            }
        }
    }

    /// Reads and checks one action per env.
    fn actions(&self, actions: &Bound<'_, PyAny>) -> Result<Vec<Action>, PyErr> {
        let n = self.slots.len();
        let in_env = |i: usize, e: BindingError| BindingError::ActionValue(format!("env {i}: {e}"));
        let actions: Vec<Action> = match self.kind {
            ActionKind::Continuous => {
                let rows = actions.extract::<PyReadonlyArray2<'_, f64>>()?;
                let rows = rows.as_array();
                expect_rows(rows.nrows(), n)?;
                rows.outer_iter()
                    .enumerate()
                    .map(|(i, r)| {
                        checked_controls([r[0], r[1], r[2]])
                            .map(Action::Continuous)
                            .map_err(|e| in_env(i, e))
                    })
                    .collect::<Result<_, _>>()?
            }
            ActionKind::Discrete => {
                let indices = actions.extract::<PyReadonlyArray1<'_, i64>>()?;
                let indices = indices.as_array();
                expect_rows(indices.len(), n)?;
                indices
                    .iter()
                    .enumerate()
                    .map(|(i, &k)| {
                        checked_index(k)
                            .map(Action::GymDiscrete)
                            .map_err(|e| in_env(i, e))
                    })
                    .collect::<Result<_, _>>()?
            }
        };
        Ok(actions)
    }
}

/// A crew of `num_threads` threads.
fn crew(num_threads: usize) -> Result<Crew, BindingError> {
    if num_threads == 0 {
        return Err(BindingError::Option(
            "num_threads must be at least 1".into(),
        ));
    }
    Crew::new(num_threads, "kerb-racing")
        .map_err(|e| BindingError::Option(format!("cannot start {num_threads} threads: {e}")))
}

/// Checks that there is one action per env.
fn expect_rows(got: usize, n: usize) -> Result<(), BindingError> {
    if got == n {
        Ok(())
    } else {
        Err(BindingError::ActionValue(format!(
            "got actions for {got} envs, expected {n}"
        )))
    }
}

impl Drop for VecEnv {
    /// Finishes a pending `step_async` first: its threads write into the array this frees.
    fn drop(&mut self) {
        self.crew.join();
    }
}

impl Call {
    /// Thread `thread` of `threads`' share: it starts with its own block of envs (from
    /// thread·N/threads on), so that an env tends to stay on one core from call to call (its
    /// state stays in that core's cache), and then takes whatever the others have not started:
    /// a helper that starts late, or an env that resets inside its step, leaves no thread idle.
    fn share(&self, thread: usize, threads: usize) {
        let n = self.claimed.len();
        let first = thread * n / threads;
        for k in 0..n {
            let i = (first + k) % n;
            if !self.claimed[i].swap(true, Ordering::AcqRel) {
                self.run_env(i);
            }
        }
    }

    /// Env `i`'s part of the call, by the thread that claimed it.
    fn run_env(&self, i: usize) {
        let mut slot = lock(&self.slots[i]);
        // SAFETY: the row is inside the array (i < N rows of FRAME_BYTES), and this thread
        // alone holds it: it won env i's claim.
        let frame = unsafe {
            std::slice::from_raw_parts_mut(self.frames.0.add(i * FRAME_BYTES), FRAME_BYTES)
        };
        let outcome = match &self.work {
            Work::Reset { seeds, randomize } => {
                slot.env.reset_with(seeds[i], *randomize);
                slot.ended = false;
                draw(&slot.env, frame);
                Outcome::default()
            }
            Work::Step { actions, autoreset } => advance(&mut slot, actions[i], *autoreset, frame),
        };
        *lock(&self.outcomes[i]) = outcome;
    }
}

/// A lock, also after a panic elsewhere (an env that panicked mid-step is not used again in a
/// way that matters: the panic reached Python).
fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// One env's step under the autoreset rule, its observation drawn into `frame`.
fn advance(slot: &mut Slot, action: Action, autoreset: Autoreset, frame: &mut [u8]) -> Outcome {
    if autoreset == Autoreset::NextStep && slot.ended {
        slot.env.reset_continue();
        slot.ended = false;
        draw(&slot.env, frame);
        return Outcome::default();
    }
    let step = slot
        .env
        .step(action)
        .expect("the action was checked and the env was reset");
    let mut outcome = Outcome {
        reward: step.reward,
        terminated: step.terminated,
        truncated: step.truncated,
        stepped: true,
        info: step.info,
        final_frame: None,
    };
    draw(&slot.env, frame);
    let ended = outcome.terminated || outcome.truncated;
    match autoreset {
        Autoreset::NextStep => slot.ended = ended,
        Autoreset::SameStep if ended => {
            outcome.final_frame = Some(frame.to_vec());
            slot.env.reset_continue();
            draw(&slot.env, frame);
        }
        Autoreset::SameStep => {}
    }
    outcome
}

/// Draws an env that has been reset (so drawing cannot fail).
fn draw(env: &CarRacing, frame: &mut [u8]) {
    draw_observation(env, frame).expect("the env was reset");
}

/// The step info of the envs `reported` picks, as Gymnasium batches it: per key an array
/// (zero where an env did not report) and a `_key` mask; `lap_finished` only for envs that
/// reported the end of an episode. Empty when no env reports.
fn step_infos<'py>(
    py: Python<'py>,
    outcomes: &[Outcome],
    reported: impl Fn(&Outcome) -> bool,
) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    let mask: Vec<bool> = outcomes.iter().map(&reported).collect();
    if mask.iter().any(|&m| m) {
        // The dtypes Gymnasium gives Python ints, floats and bools.
        let put = InfoColumns {
            dict: &dict,
            outcomes,
            mask: &mask,
        };
        put.column("tiles_visited", |i| i.tiles_visited as i64)?;
        put.column("total_tiles", |i| i.total_tiles as i64)?;
        put.column("speed", |i| i.speed)?;
        put.column("on_grass", |i| i.on_grass)?;
        put.column("steps", |i| i64::from(i.steps))?;
        let lap_reported: Vec<bool> = outcomes
            .iter()
            .zip(&mask)
            .map(|(o, &m)| m && o.info.lap_finished.is_some())
            .collect();
        if lap_reported.iter().any(|&m| m) {
            let put = InfoColumns {
                mask: &lap_reported,
                ..put
            };
            put.column("lap_finished", |i| i.lap_finished == Some(true))?;
        }
    }
    Ok(dict)
}

/// Writes info columns (a value array and its `_key` mask) into one dict.
#[derive(Clone, Copy)]
struct InfoColumns<'a, 'py> {
    dict: &'a Bound<'py, PyDict>,
    outcomes: &'a [Outcome],
    /// The envs that report the keys.
    mask: &'a [bool],
}

impl InfoColumns<'_, '_> {
    /// Sets `key` to `value` of each reporting env's info (zero elsewhere) and `_key` to the
    /// mask (an array of its own per key, as Gymnasium's).
    fn column<T: Element + Default>(
        &self,
        key: &str,
        value: impl Fn(&StepInfo) -> T,
    ) -> PyResult<()> {
        let py = self.dict.py();
        let values = self
            .outcomes
            .iter()
            .zip(self.mask)
            .map(|(o, &m)| if m { value(&o.info) } else { T::default() });
        self.dict.set_item(key, PyArray1::from_iter(py, values))?;
        self.dict
            .set_item(format!("_{key}"), PyArray1::from_slice(py, self.mask))
    }
}

/// Under `SameStep`, `final_obs` as Gymnasium's: an object array holding the last frame of each
/// env that ended and None for the others.
fn final_observations<'py>(
    py: Python<'py>,
    outcomes: &[Outcome],
) -> PyResult<Bound<'py, PyArray1<Py<PyAny>>>> {
    let frames: Vec<Py<PyAny>> = outcomes
        .iter()
        .map(|o| match &o.final_frame {
            Some(frame) => frame_from(py, frame).into_any().unbind(),
            None => py.None(),
        })
        .collect();
    Ok(PyArray1::from_vec(py, frames))
}
