//! NumPy arrays for frames, and drawing the current scene into them.

use kerb_env::{CarRacing, EnvError, FRAME_BYTES, Renderer, STATE_H, STATE_W, render_observation};
use numpy::{PyArray3, PyArray4, PyArrayMethods};
use pyo3::prelude::*;

/// A new zeroed H×W×3 `uint8` array.
pub(crate) fn frame_array(py: Python<'_>, height: usize, width: usize) -> Bound<'_, PyArray3<u8>> {
    PyArray3::zeros(py, [height, width, 3], false)
}

/// A new (n, 96, 96, 3) `uint8` array for a batch of observations, left as the allocator gave
/// it: zeroing it would be a serial pass over every byte (0.4 MB at 16 envs) that the envs
/// overwrite anyway. The caller draws every frame before Python sees the array.
pub(crate) fn unfilled_batch_array(py: Python<'_>, n: usize) -> Bound<'_, PyArray4<u8>> {
    // SAFETY: the bytes come from NumPy's allocator (C, across the FFI boundary) and are only
    // written before they are read: the renderer's resolve pass stores every pixel of a frame
    // (kerb-env's `Coverage::resolve`), and every caller draws every frame.
    unsafe { PyArray4::new(py, [n, STATE_H, STATE_W, 3], false) }
}

/// A new 96×96×3 array holding a copy of `frame`.
pub(crate) fn frame_from<'py>(py: Python<'py>, frame: &[u8]) -> Bound<'py, PyArray3<u8>> {
    let array = frame_array(py, STATE_H, STATE_W);
    array
        .readwrite()
        .as_slice_mut()
        .expect("a new array is contiguous")
        .copy_from_slice(frame);
    array
}

/// Draws the env's current 96×96 observation into `out` (`FRAME_BYTES` long).
pub(crate) fn draw_observation(env: &CarRacing, out: &mut [u8]) -> Result<(), EnvError> {
    debug_assert_eq!(out.len(), FRAME_BYTES);
    render_observation(&env.scene()?, out);
    Ok(())
}

/// The env's current observation as a new array.
pub(crate) fn observation<'py>(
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
pub(crate) fn video<'py>(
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
