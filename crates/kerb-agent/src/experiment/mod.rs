//! Experiments: arms × seeds, each run's policy evaluated on named track sets, the arms
//! compared with paired statistics and a decision taken by a rule written down before the runs.
//! This module is what an experiment means and how its results are summarised; running one
//! (`kerb experiment run`, or the service's experiment jobs) is its callers' work.

pub mod report;
pub mod spec;
pub mod stats;
pub mod summary;

pub use spec::{
    ArmSpec, Decision, DecisionStatistic, EvaluationProtocol, ExperimentSpec, SpecError,
    check_extension_keys,
};
pub use summary::{ExperimentSummary, RunResult, summarize};
