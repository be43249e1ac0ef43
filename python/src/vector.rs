//! `kerb_racing._kerb_racing.VecEnv`: N CarRacing envs stepped together on a thread pool with
//! the GIL released, each drawing its frame straight into its row of one NumPy array.
//! `kerb_racing.CarRacingVec` (the `gymnasium.vector.VectorEnv`) wraps it and shapes `info`.

use crate::action::{ActionKind, checked_controls, checked_index};
use crate::error::BindingError;
use crate::frames::{batch_array, draw_observation};
use crate::options::env_options;
use kerb_env::{Action, CarRacing, FRAME_BYTES, StepInfo};
use numpy::{PyArray1, PyArray4, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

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

/// What `step` returns to the Python wrapper: observations, rewards, terminations,
/// truncations, and the raw per-env arrays `info` is made of.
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
    /// None for one thread: the envs then step on the calling thread.
    pool: Option<rayon::ThreadPool>,
    reset_done: bool,
}

#[pymethods]
impl VecEnv {
    /// Builds `num_envs` envs stepped on `num_threads` threads; `autoreset` is
    /// `"next_step"` or `"same_step"`.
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
            pool: thread_pool(num_threads)?,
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
        let observations = batch_array(py, self.slots.len());
        {
            let mut view = observations.readwrite();
            let frames = view.as_slice_mut().expect("a new array is contiguous");
            let mut outcomes = vec![Outcome::default(); self.slots.len()];
            let (slots, pool) = (&mut self.slots, &self.pool);
            py.detach(|| {
                for_each_env(pool, slots, frames, &mut outcomes, |i, slot, frame, _| {
                    slot.env.reset_with(seeds[i], randomize);
                    slot.ended = false;
                    draw(&slot.env, frame);
                })
            });
        }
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
        let n = self.slots.len();
        let observations = batch_array(py, n);
        let mut outcomes = vec![Outcome::default(); n];
        {
            let mut view = observations.readwrite();
            let frames = view.as_slice_mut().expect("a new array is contiguous");
            let (slots, pool, autoreset) = (&mut self.slots, &self.pool, self.autoreset);
            py.detach(|| {
                for_each_env(pool, slots, frames, &mut outcomes, |i, slot, frame, out| {
                    *out = advance(slot, actions[i], autoreset, frame);
                })
            });
        }
        let (rewards, terminated, truncated) = (
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.reward)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.terminated)),
            PyArray1::from_iter(py, outcomes.iter().map(|o| o.truncated)),
        );
        Ok((
            observations,
            rewards,
            terminated,
            truncated,
            raw_info(py, &outcomes)?,
        ))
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

/// A pool of `num_threads` workers, or none for one thread.
fn thread_pool(num_threads: usize) -> Result<Option<rayon::ThreadPool>, BindingError> {
    match num_threads {
        0 => Err(BindingError::Option(
            "num_threads must be at least 1".into(),
        )),
        1 => Ok(None),
        n => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("kerb-racing-{i}"))
            .build()
            .map(Some)
            .map_err(|e| BindingError::Option(format!("cannot start {n} threads: {e}"))),
    }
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

/// Runs `work` on every env with its frame and outcome, on the pool when there is one.
fn for_each_env<W>(
    pool: &Option<rayon::ThreadPool>,
    slots: &mut [Slot],
    frames: &mut [u8],
    outcomes: &mut [Outcome],
    work: W,
) where
    W: Fn(usize, &mut Slot, &mut [u8], &mut Outcome) + Send + Sync,
{
    let chunks = frames.chunks_mut(FRAME_BYTES);
    match pool {
        None => {
            for (i, ((slot, frame), out)) in slots.iter_mut().zip(chunks).zip(outcomes).enumerate()
            {
                work(i, slot, frame, out);
            }
        }
        Some(pool) => pool.install(|| {
            slots
                .par_iter_mut()
                .zip(frames.par_chunks_mut(FRAME_BYTES))
                .zip(outcomes.par_iter_mut())
                .enumerate()
                .for_each(|(i, ((slot, frame), out))| work(i, slot, frame, out));
        }),
    }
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

/// The per-env arrays `info` is built from: `stepped` (false where the step was an
/// autoreset), kerb's counters, `lap_finished` as −1 (not ended), 0 or 1, and under
/// `SameStep` `final_obs` (one frame per env, zero where no episode ended).
fn raw_info<'py>(py: Python<'py>, outcomes: &[Outcome]) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    let column = |f: fn(&Outcome) -> i64| PyArray1::from_iter(py, outcomes.iter().map(f));
    dict.set_item(
        "stepped",
        PyArray1::from_iter(py, outcomes.iter().map(|o| o.stepped)),
    )?;
    dict.set_item("tiles_visited", column(|o| o.info.tiles_visited as i64))?;
    dict.set_item("total_tiles", column(|o| o.info.total_tiles as i64))?;
    dict.set_item("steps", column(|o| i64::from(o.info.steps)))?;
    dict.set_item(
        "lap_finished",
        column(|o| o.info.lap_finished.map_or(-1, i64::from)),
    )?;
    dict.set_item(
        "speed",
        PyArray1::from_iter(py, outcomes.iter().map(|o| o.info.speed)),
    )?;
    dict.set_item(
        "on_grass",
        PyArray1::from_iter(py, outcomes.iter().map(|o| o.info.on_grass)),
    )?;
    if outcomes.iter().any(|o| o.final_frame.is_some()) {
        let finals = batch_array(py, outcomes.len());
        {
            let mut view = finals.readwrite();
            let out = view.as_slice_mut().expect("a new array is contiguous");
            for (o, chunk) in outcomes.iter().zip(out.chunks_mut(FRAME_BYTES)) {
                if let Some(frame) = &o.final_frame {
                    chunk.copy_from_slice(frame);
                }
            }
        }
        dict.set_item("final_obs", finals)?;
    }
    Ok(dict)
}
