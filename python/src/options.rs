//! The constructor options both Python envs share, checked once and turned into kerb-env's
//! [`EnvOptions`].

use crate::error::BindingError;
use kerb_env::{EnvOptions, LapRule};

/// Builds kerb-env options from the Python constructor's arguments.
///
/// Observations are never rendered inside kerb-env: the bindings draw each frame straight
/// into the NumPy array they return, which saves a copy per step.
pub(crate) fn env_options(
    lap_rule: &str,
    lap_complete_percent: f64,
    max_episode_steps: Option<u32>,
    domain_randomize: bool,
) -> Result<EnvOptions, BindingError> {
    let lap_rule = match lap_rule {
        "reference" => LapRule::Reference,
        "fixed" => LapRule::Fixed,
        other => {
            return Err(BindingError::Option(format!(
                "lap_rule must be \"reference\" or \"fixed\", got {other:?}"
            )));
        }
    };
    if !(0.0..=1.0).contains(&lap_complete_percent) {
        return Err(BindingError::Option(format!(
            "lap_complete_percent must be a fraction in [0, 1], got {lap_complete_percent}"
        )));
    }
    if max_episode_steps == Some(0) {
        return Err(BindingError::Option(
            "max_episode_steps must be positive (or None for no limit)".into(),
        ));
    }
    Ok(EnvOptions {
        max_episode_steps,
        lap_rule,
        lap_complete_percent,
        render_observation: false,
        domain_randomize,
        ..EnvOptions::default()
    })
}
