//! Turning the Python objects an agent passes into kerb-env actions, with Gymnasium's action
//! spaces as the rule: `Box([-1, 0, 0], [1, 1, 1], (3,), float32)` or `Discrete(5)`.
//!
//! The reference env accepts anything and lets out-of-range values act on the physics (a
//! brake of 2 brakes harder); here a value outside the space is an error, so a bug in an agent
//! shows up at once instead of as a different task.

use crate::error::BindingError;
use kerb_env::{Action, Controls};
use numpy::{PyArrayDescrMethods, PyReadonlyArray1, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;

/// Which of Gymnasium's two action spaces an env uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ActionKind {
    /// `Box(3)`: steer, gas, brake.
    Continuous,
    /// `Discrete(5)`: nothing, right, left, gas, brake.
    Discrete,
}

/// Size of Gymnasium's discrete action table.
pub(crate) const DISCRETE_ACTIONS: i64 = 5;

impl ActionKind {
    /// From Gymnasium's `continuous` constructor flag.
    pub(crate) fn from_continuous(continuous: bool) -> ActionKind {
        if continuous {
            ActionKind::Continuous
        } else {
            ActionKind::Discrete
        }
    }

    /// Reads one action of this kind from a Python object.
    pub(crate) fn parse(self, action: &Bound<'_, PyAny>) -> Result<Action, BindingError> {
        match self {
            ActionKind::Continuous => continuous(action).map(Action::Continuous),
            ActionKind::Discrete => discrete(action).map(Action::GymDiscrete),
        }
    }
}

/// A `Discrete(5)` action: a Python or NumPy integer (a 0-d integer array included).
pub(crate) fn discrete(action: &Bound<'_, PyAny>) -> Result<usize, BindingError> {
    let index: i64 = action.extract().map_err(|_| {
        BindingError::ActionType(format!(
            "discrete action must be an integer in 0..{DISCRETE_ACTIONS}, got {}",
            describe(action)
        ))
    })?;
    checked_index(index)
}

/// Checks a discrete index against the table.
pub(crate) fn checked_index(index: i64) -> Result<usize, BindingError> {
    if (0..DISCRETE_ACTIONS).contains(&index) {
        Ok(index as usize)
    } else {
        Err(BindingError::ActionValue(format!(
            "discrete action {index} is out of range 0..{DISCRETE_ACTIONS}"
        )))
    }
}

/// A `Box(3)` action: a NumPy array of shape (3,) with a real dtype, or a sequence of three
/// numbers.
pub(crate) fn continuous(action: &Bound<'_, PyAny>) -> Result<Controls, BindingError> {
    let values = match action.cast::<PyUntypedArray>() {
        Ok(array) => array_values(array)?,
        Err(_) => sequence_values(action)?,
    };
    checked_controls(values)
}

/// The three numbers of a NumPy action, converted to f64 (float32, the space's dtype, first).
fn array_values(array: &Bound<'_, PyUntypedArray>) -> Result<[f64; 3], BindingError> {
    let dtype = array.dtype();
    let kind = dtype.kind();
    if !matches!(kind, b'f' | b'i' | b'u') {
        return Err(BindingError::ActionType(format!(
            "continuous action must hold real numbers, got an array of dtype {}",
            describe(dtype.as_any())
        )));
    }
    if array.shape() != [3] {
        return Err(BindingError::ActionValue(format!(
            "continuous action must have shape (3,) [steer, gas, brake], got shape {:?}",
            array.shape()
        )));
    }
    if let Ok(values) = array.extract::<PyReadonlyArray1<'_, f32>>() {
        let v = values.as_array();
        return Ok([v[0], v[1], v[2]].map(f64::from));
    }
    // Any other real dtype (float64, integers): NumPy's own conversion.
    let converted = array
        .call_method1("astype", ("float64",))
        .and_then(|a| a.extract::<PyReadonlyArray1<'_, f64>>())
        .map_err(|e| BindingError::ActionType(format!("continuous action: {e}")))?;
    let v = converted.as_array();
    Ok([v[0], v[1], v[2]])
}

/// The three numbers of a list, tuple or other sequence.
fn sequence_values(action: &Bound<'_, PyAny>) -> Result<[f64; 3], BindingError> {
    let type_error = || {
        BindingError::ActionType(format!(
            "continuous action must be 3 numbers [steer, gas, brake], got {}",
            describe(action)
        ))
    };
    if action.is_instance_of::<pyo3::types::PyString>() {
        return Err(type_error());
    }
    let values: Vec<f64> = action.extract().map_err(|_| type_error())?;
    <[f64; 3]>::try_from(values.as_slice()).map_err(|_| {
        BindingError::ActionValue(format!(
            "continuous action must have 3 values [steer, gas, brake], got {}",
            values.len()
        ))
    })
}

/// Finite and inside the Box: steer in [−1, 1], gas and brake in [0, 1].
pub(crate) fn checked_controls([steer, gas, brake]: [f64; 3]) -> Result<Controls, BindingError> {
    let controls = Controls { steer, gas, brake }.validated()?;
    if controls != (Controls { steer, gas, brake }) {
        return Err(BindingError::ActionValue(format!(
            "continuous action [{steer}, {gas}, {brake}] is outside the action space \
             (steer in [-1, 1], gas and brake in [0, 1])"
        )));
    }
    Ok(controls)
}

/// A short description of a Python value for error messages: its type and repr.
fn describe(value: &Bound<'_, PyAny>) -> String {
    let type_name = value
        .get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into());
    let repr = value
        .repr()
        .map(|r| r.to_string())
        .unwrap_or_else(|_| "?".into());
    let repr: String = repr.chars().take(80).collect();
    format!("{type_name} {repr}")
}
