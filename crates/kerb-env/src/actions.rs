//! The actions an agent can take: continuous controls, Gymnasium's 5 discrete actions and the
//! paper's 12-action table, each defined once here.

use thiserror::Error;

/// Continuous car controls, as Gymnasium's `Box([-1, 0, 0], [1, 1, 1])` action.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Controls {
    /// −1 full left … +1 full right (the env steers the wheels by −steer).
    pub steer: f64,
    /// 0 … 1; the car ramps gas up by at most 0.1 per step.
    pub gas: f64,
    /// 0 … 1; 0.9 or more locks the wheels.
    pub brake: f64,
}

/// Why an action was refused.
#[derive(Debug, Error, PartialEq)]
pub enum ActionError {
    /// A control value was NaN or infinite.
    #[error("action component `{component}` is not a finite number ({value})")]
    NotFinite {
        /// Which control: steer, gas or brake.
        component: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A discrete action index outside its table.
    #[error("discrete action {index} is out of range 0..{count}")]
    OutOfRange {
        /// The index given.
        index: usize,
        /// The size of the table.
        count: usize,
    },
}

impl Controls {
    /// Checks that every component is finite and clamps each into its Box range
    /// (steer to [−1, 1], gas and brake to [0, 1]).
    pub fn validated(self) -> Result<Controls, ActionError> {
        for (component, value) in [
            ("steer", self.steer),
            ("gas", self.gas),
            ("brake", self.brake),
        ] {
            if !value.is_finite() {
                return Err(ActionError::NotFinite { component, value });
            }
        }
        Ok(Controls {
            steer: self.steer.clamp(-1.0, 1.0),
            gas: self.gas.clamp(0.0, 1.0),
            brake: self.brake.clamp(0.0, 1.0),
        })
    }
}

/// An action in one of the supported action spaces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// Raw continuous controls (validated and clamped by the env).
    Continuous(Controls),
    /// An index into Gymnasium's `Discrete(5)` table, [`GYM_DISCRETE`].
    GymDiscrete(usize),
    /// An index into the paper's 12-action table, [`PAPER_ACTIONS`].
    Paper(usize),
}

impl Action {
    /// The controls this action stands for, after validation.
    pub fn controls(self) -> Result<Controls, ActionError> {
        match self {
            Action::Continuous(c) => c.validated(),
            Action::GymDiscrete(i) => lookup(&GYM_DISCRETE, i),
            Action::Paper(i) => lookup(&PAPER_ACTIONS, i),
        }
    }
}

fn lookup(table: &[Controls], index: usize) -> Result<Controls, ActionError> {
    table.get(index).copied().ok_or(ActionError::OutOfRange {
        index,
        count: table.len(),
    })
}

const fn controls(steer: f64, gas: f64, brake: f64) -> Controls {
    Controls { steer, gas, brake }
}

/// Gymnasium's discrete actions: do nothing, steer right, steer left, gas 0.2, brake 0.8.
/// Expressed as continuous controls (steer right = +0.6 gives a wheel target of −0.6).
pub(crate) const GYM_DISCRETE: [Controls; 5] = [
    controls(0.0, 0.0, 0.0),
    controls(0.6, 0.0, 0.0),
    controls(-0.6, 0.0, 0.0),
    controls(0.0, 0.2, 0.0),
    controls(0.0, 0.0, 0.8),
];

/// The paper's Table 1, row by row, in the index order of the seed code and its checkpoints:
/// (steer, gas, brake) for steer ∈ {−1, 0, 1} within rows gas+brake, gas, brake, coast.
pub const PAPER_ACTIONS: [Controls; 12] = [
    controls(-1.0, 1.0, 0.5),
    controls(0.0, 1.0, 0.5),
    controls(1.0, 1.0, 0.5),
    controls(-1.0, 1.0, 0.0),
    controls(0.0, 1.0, 0.0),
    controls(1.0, 1.0, 0.0),
    controls(-1.0, 0.0, 0.5),
    controls(0.0, 0.0, 0.5),
    controls(1.0, 0.0, 0.5),
    controls(-1.0, 0.0, 0.0),
    controls(0.0, 0.0, 0.0),
    controls(1.0, 0.0, 0.0),
];

/// Number of actions in the paper's table, the Q-network's output width.
pub const PAPER_ACTION_COUNT: usize = PAPER_ACTIONS.len();

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_values_are_clamped() {
        let c = Action::Continuous(controls(3.0, -1.0, 2.0))
            .controls()
            .unwrap();
        assert_eq!(c, controls(1.0, 0.0, 1.0));
    }

    #[test]
    fn nan_is_refused_with_the_component_named() {
        let err = Action::Continuous(controls(0.0, f64::NAN, 0.0))
            .controls()
            .unwrap_err();
        assert!(matches!(
            err,
            ActionError::NotFinite {
                component: "gas",
                ..
            }
        ));
    }

    #[test]
    fn discrete_indices_are_checked() {
        assert_eq!(
            Action::Paper(12).controls(),
            Err(ActionError::OutOfRange {
                index: 12,
                count: 12
            })
        );
        assert_eq!(Action::GymDiscrete(3).controls().unwrap().gas, 0.2);
        assert_eq!(
            Action::Paper(4).controls().unwrap(),
            controls(0.0, 1.0, 0.0)
        );
    }
}
