//! `kerb_racing._kerb_racing.Env`: one CarRacing episode at a time, the core that
//! `kerb_racing.CarRacing` (the `gymnasium.Env`) wraps.

use crate::action::ActionKind;
use crate::error::BindingError;
use crate::frames;
use crate::options::env_options;
use kerb_env::{CarRacing, Renderer, StepInfo, WINDOW_H, WINDOW_W};
use numpy::{PyArray2, PyArray3};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// What `step` returns: observation, reward, terminated, truncated, info.
type StepResult<'py> = (
    Bound<'py, PyArray3<u8>>,
    f64,
    bool,
    bool,
    Bound<'py, PyDict>,
);

/// One CarRacing environment.
#[pyclass(module = "kerb_racing._kerb_racing", name = "Env")]
pub struct Env {
    env: CarRacing,
    kind: ActionKind,
    /// The 600×400 `rgb_array` renderer, made on the first `render_video`.
    video: Option<Renderer>,
    /// The 1000×800 window renderer (`render_mode="human"`), made on the first
    /// `render_window`.
    window: Option<Renderer>,
}

#[pymethods]
impl Env {
    /// Builds an env; `max_episode_steps=None` leaves truncation to Gymnasium's `TimeLimit`.
    #[new]
    #[pyo3(signature = (continuous, lap_rule, lap_complete_percent, max_episode_steps, domain_randomize))]
    fn new(
        continuous: bool,
        lap_rule: &str,
        lap_complete_percent: f64,
        max_episode_steps: Option<u32>,
        domain_randomize: bool,
    ) -> Result<Self, BindingError> {
        let options = env_options(
            lap_rule,
            lap_complete_percent,
            max_episode_steps,
            domain_randomize,
        )?;
        Ok(Env {
            env: CarRacing::new(options),
            kind: ActionKind::from_continuous(continuous),
            video: None,
            window: None,
        })
    }

    /// Starts an episode on the track of `seed`, or on the next track of the current random
    /// stream when `seed` is None, under domain randomisation with new colours unless
    /// `randomize` is false; returns the first observation.
    #[pyo3(signature = (seed, randomize))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        randomize: bool,
    ) -> Result<Bound<'py, PyArray3<u8>>, BindingError> {
        self.env.reset_with(seed, randomize);
        Ok(frames::observation(py, &self.env)?)
    }

    /// The colours of the current episode: `(road, background, grass)`, each `[r, g, b]` as
    /// floats (Gymnasium's `road_color`, `bg_color`, `grass_color`).
    fn colours(&self) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let c = self.env.colours();
        (c.road, c.background, c.grass)
    }

    /// One agent step: `(observation, reward, terminated, truncated, info)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> Result<StepResult<'py>, PyErr> {
        let action = self.kind.parse(action)?;
        let step = self.env.step(action).map_err(BindingError::from)?;
        let (reward, terminated, truncated, info) =
            (step.reward, step.terminated, step.truncated, step.info);
        let observation = frames::observation(py, &self.env).map_err(BindingError::from)?;
        Ok((
            observation,
            reward,
            terminated,
            truncated,
            info_dict(py, &info)?,
        ))
    }

    /// The current 96×96 observation (`render_mode="state_pixels"`).
    fn render_observation<'py>(
        &self,
        py: Python<'py>,
    ) -> Result<Bound<'py, PyArray3<u8>>, BindingError> {
        Ok(frames::observation(py, &self.env)?)
    }

    /// The current 600×400 frame with the HUD (`render_mode="rgb_array"`; 400×600×3).
    fn render_video<'py>(
        &mut self,
        py: Python<'py>,
    ) -> Result<Bound<'py, PyArray3<u8>>, BindingError> {
        let renderer = self.video.get_or_insert_with(Renderer::video);
        Ok(frames::video(py, &self.env, renderer)?)
    }

    /// The whole 1000×800 surface, as Gymnasium's `render_mode="human"` window shows it.
    fn render_window<'py>(
        &mut self,
        py: Python<'py>,
    ) -> Result<Bound<'py, PyArray3<u8>>, BindingError> {
        let renderer = self.window.get_or_insert_with(|| {
            Renderer::new(WINDOW_W as usize, WINDOW_H as usize)
                .expect("1000x800 is a valid frame size")
        });
        Ok(frames::video(py, &self.env, renderer)?)
    }

    /// The current track's centre line: one row `[alpha, beta, x, y]` per tile, as
    /// Gymnasium's `env.unwrapped.track`.
    fn track<'py>(&self, py: Python<'py>) -> Result<Bound<'py, PyArray2<f64>>, PyErr> {
        let track = self.env.track().map_err(BindingError::from)?;
        let rows: Vec<Vec<f64>> = track
            .points
            .iter()
            .map(|p| vec![p.alpha, p.beta, p.x, p.y])
            .collect();
        Ok(PyArray2::from_vec2(py, &rows)?)
    }

    /// Sum of the rewards returned this episode.
    fn episode_return(&self) -> f64 {
        self.env.episode_return()
    }

    /// Refuses pickling with the reason (the state lives in Rust and cannot be rebuilt).
    fn __reduce__(&self) -> PyResult<()> {
        Err(pyo3::exceptions::PyTypeError::new_err(
            "a kerb_racing env cannot be pickled or copied: its physics state lives in Rust; \
             make a new env with the same arguments and reset it with the same seed instead",
        ))
    }
}

/// `info` as Gymnasium users expect it: kerb's counters, plus `lap_finished` on termination
/// (Gymnasium's only key).
pub(crate) fn info_dict<'py>(py: Python<'py>, info: &StepInfo) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    dict.set_item("tiles_visited", info.tiles_visited)?;
    dict.set_item("total_tiles", info.total_tiles)?;
    dict.set_item("speed", info.speed)?;
    dict.set_item("on_grass", info.on_grass)?;
    dict.set_item("steps", info.steps)?;
    if let Some(lap_finished) = info.lap_finished {
        dict.set_item("lap_finished", lap_finished)?;
    }
    Ok(dict)
}
