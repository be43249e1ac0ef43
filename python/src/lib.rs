//! The compiled half of the `kerb_racing` Python package: kerb-env's CarRacing behind PyO3.
//!
//! `Env` is one environment, `VecEnv` N of them stepped on threads with the GIL released. The
//! Python half (`kerb_racing/`) wraps them as a `gymnasium.Env` and a
//! `gymnasium.vector.VectorEnv`; everything Gymnasium-shaped lives there, everything per step
//! here.

mod action;
mod crew;
mod error;
mod frames;
mod options;
mod single;
mod vector;

use pyo3::prelude::*;

/// The `kerb_racing._kerb_racing` module.
#[pymodule]
fn _kerb_racing(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<single::Env>()?;
    module.add_class::<vector::VecEnv>()?;
    module.add("STATE_W", kerb_env::STATE_W)?;
    module.add("STATE_H", kerb_env::STATE_H)?;
    module.add("VIDEO_W", kerb_env::VIDEO_W)?;
    module.add("VIDEO_H", kerb_env::VIDEO_H)?;
    module.add("MAX_EPISODE_STEPS", kerb_env::MAX_EPISODE_STEPS)?;
    module.add("TRACK_SETS", track_sets(module.py())?)?;
    Ok(())
}

/// kerb's named track sets, `{name: (first track seed, tracks)}`: the seeds `env.reset(seed=…)`
/// takes to play the tracks kerb reports on (`test`), chooses on (`validation`) or judges a
/// choice on (`heldout`).
fn track_sets(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyDict>> {
    let sets = pyo3::types::PyDict::new(py);
    for set in kerb_env::TrackSet::ALL {
        sets.set_item(set.name(), (set.first_seed(), set.default_episodes()))?;
    }
    Ok(sets)
}
