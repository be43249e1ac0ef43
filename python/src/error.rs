//! The package's errors, and the Python exception each one becomes: a bad value is a
//! `ValueError`, a value of the wrong kind a `TypeError`, stepping before `reset` Gymnasium's
//! own `ResetNeeded`.

use kerb_env::{ActionError, EnvError};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use thiserror::Error;

/// Why a call into the environment was refused.
#[derive(Debug, Error)]
pub enum BindingError {
    /// The action is of a kind the action space cannot hold (a string, a float index, …).
    #[error("{0}")]
    ActionType(String),
    /// The action has the right kind but a bad value (shape, range, NaN).
    #[error("{0}")]
    ActionValue(String),
    /// kerb-env refused the action (NaN or infinite control, index outside the table).
    #[error("invalid action: {0}")]
    Env(#[from] ActionError),
    /// `step` before the first `reset`.
    #[error("step called before reset: call reset() first")]
    NotReset,
    /// A constructor argument kerb cannot honour.
    #[error("{0}")]
    Option(String),
    /// `step`, `step_async` or `reset` while a `step_async` waits for its `step_wait`.
    #[error("a step_async is pending: call step_wait first")]
    StepPending,
    /// `step_wait` without a `step_async` before it.
    #[error("step_wait called without a step_async before it")]
    NoStepPending,
}

impl From<EnvError> for BindingError {
    fn from(error: EnvError) -> Self {
        match error {
            EnvError::Action(action) => BindingError::Env(action),
            EnvError::NotReset => BindingError::NotReset,
        }
    }
}

impl From<BindingError> for PyErr {
    fn from(error: BindingError) -> PyErr {
        let message = error.to_string();
        match error {
            BindingError::ActionType(_) => PyTypeError::new_err(message),
            BindingError::ActionValue(_) | BindingError::Env(_) | BindingError::Option(_) => {
                PyValueError::new_err(message)
            }
            BindingError::NotReset => reset_needed(message),
            BindingError::StepPending | BindingError::NoStepPending => {
                PyRuntimeError::new_err(message)
            }
        }
    }
}

/// Gymnasium's `ResetNeeded`, the exception its `OrderEnforcing` wrapper raises for the same
/// mistake, so code that catches it works with or without `gymnasium.make`.
fn reset_needed(message: String) -> PyErr {
    Python::attach(|py| {
        let class = py
            .import("gymnasium.error")
            .and_then(|module| module.getattr("ResetNeeded"));
        match class {
            Ok(class) => {
                PyErr::from_type(class.cast_into().expect("ResetNeeded is a class"), message)
            }
            Err(_) => PyRuntimeError::new_err(message),
        }
    })
}
