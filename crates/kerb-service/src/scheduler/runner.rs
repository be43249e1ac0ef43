//! The seam between the scheduler and the RL core: a [`JobRunner`] runs one job's training or
//! evaluation on the job's thread. [`CoreRunner`] is kerb's own loops; tests wrap it to hold a
//! run at a point of their choosing.

use kerb_agent::run::{
    self, CancelToken, EvalOutcome, EvalRequest, RunObserver, TrainOutcome, TrainRequest,
};

/// Runs the RL core for the scheduler; the seam where tests can drive a job step by step.
pub trait JobRunner: Send + Sync + 'static {
    /// Trains (see [`run::train()`]).
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome>;

    /// Evaluates (see [`run::evaluate`]).
    fn evaluate(
        &self,
        request: &EvalRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome>;
}

/// The real runner: kerb's training and evaluation loops.
#[derive(Clone, Copy, Debug, Default)]
pub struct CoreRunner;

impl JobRunner for CoreRunner {
    fn train(
        &self,
        request: &TrainRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<TrainOutcome> {
        run::train(request, observer, cancel)
    }

    fn evaluate(
        &self,
        request: &EvalRequest,
        observer: &mut dyn RunObserver,
        cancel: &CancelToken,
    ) -> anyhow::Result<EvalOutcome> {
        run::evaluate(request, observer, cancel)
    }
}
