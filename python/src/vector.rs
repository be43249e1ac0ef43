//! `kerb_racing._kerb_racing.VecEnv`: N CarRacing envs stepped together by a [`Crew`] (the
//! calling thread and kept helpers) with the GIL released, each drawing its frame straight into
//! its row of one NumPy array. `kerb_racing.CarRacingVec` (the `gymnasium.vector.VectorEnv`)
//! wraps it.
//!
//! Everything a call does outside the envs runs on one thread and so bounds what threads can
//! gain at small batches (Amdahl): the result arrays are left unzeroed (every byte is drawn),
//! and `info` is built here in Gymnasium's vector layout at once rather than from raw arrays in
//! Python.

use crate::action::{ActionKind, checked_controls, checked_index};
use crate::crew::Crew;
use crate::error::BindingError;
use crate::frames::{draw_observation, frame_from, unfilled_batch_array};
use crate::options::env_options;
use kerb_env::{Action, CarRacing, FRAME_BYTES, StepInfo};
use numpy::{Element, PyArray1, PyArray4, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::{Mutex, PoisonError};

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

/// One env's share of a call: its slot, its row of the observation array, its outcome.
struct Task<'a> {
    index: usize,
    slot: &'a mut Slot,
    frame: &'a mut [u8],
    outcome: &'a mut Outcome,
}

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
    slots: Vec<Slot>,
    kind: ActionKind,
    autoreset: Autoreset,
    /// The threads that step the envs, the caller's among them.
    crew: Crew,
    reset_done: bool,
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
                .map(|_| Slot {
                    env: CarRacing::new(options.clone()),
                    ended: false,
                })
                .collect(),
            kind: ActionKind::from_continuous(continuous),
            autoreset,
            crew: crew(num_threads)?,
            reset_done: false,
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
        let mut outcomes = vec![Outcome::default(); self.slots.len()];
        let observations = self.run(py, &mut outcomes, |task| {
            task.slot.env.reset_with(seeds[task.index], randomize);
            task.slot.ended = false;
            draw(&task.slot.env, task.frame);
        });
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
        if !self.reset_done {
            return Err(BindingError::NotReset.into());
        }
        let actions = self.actions(actions)?;
        let mut outcomes = vec![Outcome::default(); self.slots.len()];
        let autoreset = self.autoreset;
        let observations = self.run(py, &mut outcomes, |task| {
            *task.outcome = advance(task.slot, actions[task.index], autoreset, task.frame);
        });
        Ok((
            observations,
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.reward)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.terminated)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.truncated)),
            self.infos(py, &outcomes)?,
        ))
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

    /// Refuses pickling with the reason (the state lives in Rust and cannot be rebuilt).
    fn __reduce__(&self) -> PyResult<()> {
        Err(pyo3::exceptions::PyTypeError::new_err(
            "a kerb_racing vector env cannot be pickled or copied: its physics state lives in \
             Rust; make a new one with the same arguments and reset it with the same seed",
        ))
    }
}

impl VecEnv {
    /// Runs `work` on every env with the GIL released, drawing into a new (N, 96, 96, 3)
    /// array, which it returns.
    fn run<'py, W>(
        &mut self,
        py: Python<'py>,
        outcomes: &mut [Outcome],
        work: W,
    ) -> Bound<'py, PyArray4<u8>>
    where
        W: Fn(Task<'_>) + Send + Sync,
    {
        let observations = unfilled_batch_array(py, self.slots.len());
        {
            let mut view = observations.readwrite();
            let frames = view.as_slice_mut().expect("a new array is contiguous");
            let (slots, crew) = (&mut self.slots, &self.crew);
            py.detach(|| for_each_env(crew, slots, frames, outcomes, work));
        }
        observations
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

/// Runs `work` on every env's task, spread over the crew's threads.
///
/// Thread k of T starts with its own block of envs (from k·N/T on), so that an env tends to
/// stay on one core from call to call (its state stays in that core's cache), and then takes
/// whatever the others have not started: a helper that starts late, or an env that resets
/// inside its step, does not leave the others idle.
fn for_each_env<W>(
    crew: &Crew,
    slots: &mut [Slot],
    frames: &mut [u8],
    outcomes: &mut [Outcome],
    work: W,
) where
    W: Fn(Task<'_>) + Sync,
{
    let tasks: Vec<Mutex<Option<Task<'_>>>> = slots
        .iter_mut()
        .zip(frames.chunks_mut(FRAME_BYTES))
        .zip(outcomes)
        .enumerate()
        .map(|(index, ((slot, frame), outcome))| {
            Mutex::new(Some(Task {
                index,
                slot,
                frame,
                outcome,
            }))
        })
        .collect();
    let (n, threads) = (tasks.len(), crew.threads());
    crew.run(&|thread| {
        let first = thread * n / threads;
        for k in 0..n {
            let claimed = tasks[(first + k) % n]
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take();
            if let Some(task) = claimed {
                work(task);
            }
        }
    });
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
