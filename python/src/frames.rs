//! NumPy arrays for frames, and drawing the current scene into them.

use kerb_env::render::{Renderer, render_observation};
use kerb_env::{CarRacing, EnvError, FRAME_BYTES, STATE_H, STATE_W};
use numpy::{PyArray3, PyArray4, PyArrayMethods};
use pyo3::prelude::*;

/// A new zeroed H×W×3 `uint8` array.
pub fn frame_array(py: Python<'_>, height: usize, width: usize) -> Bound<'_, PyArray3<u8>> {
    PyArray3::zeros(py, [height, width, 3], false)
}

/// A new (n, 96, 96, 3) `uint8` array for a batch of observations.
pub fn batch_array(py: Python<'_>, n: usize) -> Bound<'_, PyArray4<u8>> {
    PyArray4::zeros(py, [n, STATE_H, STATE_W, 3], false)
}

/// Draws the env's current 96×96 observation into `out` (`FRAME_BYTES` long).
pub fn draw_observation(env: &CarRacing, out: &mut [u8]) -> Result<(), EnvError> {
    debug_assert_eq!(out.len(), FRAME_BYTES);
    render_observation(&env.scene()?, out);
    Ok(())
}

/// The env's current observation as a new array.
pub fn observation<'py>(
    py: Python<'py>,
    env: &CarRacing,
) -> Result<Bound<'py, PyArray3<u8>>, EnvError> {
    let array = frame_array(py, STATE_H, STATE_W);
    {
        let mut view = array.readwrite();
        let out = view.as_slice_mut().expect("a new array is contiguous");
        draw_observation(env, out)?;
    }
    Ok(array)
}

/// The env's current scene through `renderer` (any size) as a new array.
pub fn video<'py>(
    py: Python<'py>,
    env: &CarRacing,
    renderer: &mut Renderer,
) -> Result<Bound<'py, PyArray3<u8>>, EnvError> {
    let array = frame_array(py, renderer.height(), renderer.width());
    {
        let mut view = array.readwrite();
        let out = view.as_slice_mut().expect("a new array is contiguous");
        renderer
            .render(&env.scene()?, out)
            .expect("the array was sized for this renderer");
    }
    Ok(array)
}
