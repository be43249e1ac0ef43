//! The job thread: runs one claimed job's plan with the [`JobRunner`], hands each event to the
//! writer through a [`Reporter`], and reports how the run ended. Also the one rule for what
//! that end makes of the job's state ([`settle`]).

use super::reporter::Reporter;
use super::runner::JobRunner;
use super::running::StopReason;
use crate::jobs::{EvalJobSettings, JobStatus};
use kerb_agent::run::{CancelToken, EvalRequest, ReturnSummary, RunEvent, TrainRequest};
use std::panic::{AssertUnwindSafe, catch_unwind};
use tokio::sync::{mpsc, oneshot};

/// What the job thread sends the writer.
pub(super) enum WorkerMsg {
    /// An event, and where to say that it is stored (or why it is not).
    Event(RunEvent, oneshot::Sender<Result<(), String>>),
    /// The run's end, once its last event is stored (or failed).
    Done(Result<RunEnd, String>),
}

/// How a run returned.
#[derive(Debug)]
pub(super) struct RunEnd {
    pub(super) cancelled: bool,
    pub(super) eval_summary: Option<ReturnSummary>,
}

/// What a claimed job will run.
pub(super) enum Plan {
    Train(TrainRequest),
    Eval(EvalRequest, EvalJobSettings),
}

/// The job thread's body: run the plan, forwarding events, and report how it ended. A panic
/// in the run is caught so it fails the job instead of the worker.
pub(super) fn execute(
    runner: &dyn JobRunner,
    plan: Plan,
    cancel: &CancelToken,
    tx: mpsc::UnboundedSender<WorkerMsg>,
) {
    let mut reporter = Reporter::new(tx.clone());
    let mut observer = |event: &RunEvent| reporter.report(event);
    let result = catch_unwind(AssertUnwindSafe(|| match &plan {
        Plan::Train(request) => runner
            .train(request, &mut observer, cancel)
            .map(|o| RunEnd {
                cancelled: o.cancelled,
                eval_summary: None,
            }),
        Plan::Eval(request, _) => runner
            .evaluate(request, &mut observer, cancel)
            .map(|o| RunEnd {
                cancelled: o.cancelled,
                eval_summary: o.summary,
            }),
    }));
    let end = match result {
        Ok(Ok(end)) => Ok(end),
        Ok(Err(e)) => Err(format!("{e:#}")),
        Err(panic) => Err(format!("the run panicked: {}", panic_message(&panic))),
    };
    // The run's end is reported once its last event is stored (or has failed).
    let end = match (end, reporter.wait_for_writer()) {
        (Ok(_), Err(e)) => Err(format!("{e:#}")),
        (end, _) => end,
    };
    reporter.log_waits();
    let _ = tx.send(WorkerMsg::Done(end));
}

fn panic_message(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// The state a finished run leaves its job in; `None` when the row is no longer ours.
pub(super) fn settle(
    end: &Result<RunEnd, String>,
    reason: Option<&StopReason>,
) -> Option<(JobStatus, Option<String>)> {
    match (end, reason) {
        (_, Some(StopReason::LostLease)) => None,
        (_, Some(StopReason::Store(message))) => Some((JobStatus::Failed, Some(message.clone()))),
        (Err(message), _) => Some((JobStatus::Failed, Some(message.clone()))),
        (
            Ok(RunEnd {
                cancelled: false, ..
            }),
            _,
        ) => Some((JobStatus::Succeeded, None)),
        (Ok(_), Some(StopReason::Shutdown)) => Some((JobStatus::Queued, None)),
        (Ok(_), _) => Some((JobStatus::Cancelled, None)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ended(cancelled: bool) -> Result<RunEnd, String> {
        Ok(RunEnd {
            cancelled,
            eval_summary: None,
        })
    }

    #[test]
    fn settled_states() {
        assert_eq!(
            settle(&ended(false), None),
            Some((JobStatus::Succeeded, None))
        );
        assert_eq!(
            settle(&ended(true), Some(&StopReason::Shutdown)),
            Some((JobStatus::Queued, None))
        );
        assert_eq!(
            settle(&ended(true), Some(&StopReason::User)),
            Some((JobStatus::Cancelled, None))
        );
        assert_eq!(settle(&ended(true), Some(&StopReason::LostLease)), None);
        let failed = settle(&Err("boom".into()), None);
        assert_eq!(failed, Some((JobStatus::Failed, Some("boom".into()))));
        // A user's cancel that arrives after the run finished leaves it succeeded.
        assert_eq!(
            settle(&ended(false), Some(&StopReason::User)),
            Some((JobStatus::Succeeded, None))
        );
    }
}
