//! The job thread's side of the event writer: a [`Reporter`] hands each run event to the async
//! writer task once the previous one is stored, so the run never gets further ahead of the
//! store than one event (see the module doc of [`super`]).

use super::job::WorkerMsg;
use kerb_agent::run::RunEvent;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

/// The job thread's side of the writer's channel.
pub(super) struct Reporter {
    events: mpsc::UnboundedSender<WorkerMsg>,
    /// Where the writer will say whether the last event handed over is stored.
    unacknowledged: Option<oneshot::Receiver<Result<(), String>>>,
    /// Events handed over, and the time this thread spent blocked on the writer: what the
    /// store costs the run beyond what the CLI pays.
    reported: u64,
    waited: Duration,
}

impl Reporter {
    /// A reporter sending into `events`.
    pub(super) fn new(events: mpsc::UnboundedSender<WorkerMsg>) -> Reporter {
        Reporter {
            events,
            unacknowledged: None,
            reported: 0,
            waited: Duration::ZERO,
        }
    }

    /// Hands one event to the writer once the previous one is stored, blocking this (job)
    /// thread until then; an error is the failure to store the previous event.
    pub(super) fn report(&mut self, event: &RunEvent) -> anyhow::Result<()> {
        self.wait_for_writer()?;
        let (ack, stored) = oneshot::channel();
        self.events
            .send(WorkerMsg::Event(event.clone(), ack))
            .map_err(|_| anyhow::anyhow!("the service stopped listening to this run"))?;
        self.unacknowledged = Some(stored);
        self.reported += 1;
        Ok(())
    }

    /// Blocks until every event handed over is stored.
    pub(super) fn wait_for_writer(&mut self) -> anyhow::Result<()> {
        let Some(stored) = self.unacknowledged.take() else {
            return Ok(());
        };
        let started = Instant::now();
        let stored = stored.blocking_recv();
        self.waited += started.elapsed();
        match stored {
            Ok(Ok(())) => Ok(()),
            Ok(Err(message)) => Err(anyhow::anyhow!("storing a run event failed: {message}")),
            Err(_) => Err(anyhow::anyhow!(
                "the service stopped before storing an event"
            )),
        }
    }

    /// Logs what the store cost the run: events handed over and the time spent waiting.
    pub(super) fn log_waits(&self) {
        tracing::debug!(
            events = self.reported,
            waited_ms = self.waited.as_millis() as u64,
            "the run's reports waited on the store"
        );
    }
}

/// The tests play the writer by hand: they take each event off the channel and answer its
/// acknowledgement when they choose. Which report fails when an acknowledgement carries an
/// error shows exactly which acknowledgement each report waited for, with no timing involved.
#[cfg(test)]
mod tests {
    use super::*;
    use kerb_agent::run::events::EvaluationRecord;
    use kerb_agent::run::{EpisodeRules, ReturnSummary};
    use std::sync::mpsc::{Receiver, channel};
    use std::thread::JoinHandle;

    /// How long a test waits for the thread before calling it stuck.
    const STUCK: Duration = Duration::from_secs(30);

    fn evaluation_event() -> RunEvent {
        RunEvent::Evaluation(EvaluationRecord {
            episode: 1,
            rules: EpisodeRules::Standard,
            summary: ReturnSummary::of(&[1.0]).unwrap(),
        })
    }

    /// How a reporting thread ended.
    #[derive(Debug, PartialEq)]
    struct Ended {
        /// Reports that returned `Ok`.
        returned: usize,
        /// The first error, and whether it came from the final wait for the writer rather
        /// than from a report.
        error: Option<(String, bool)>,
    }

    /// A thread making `reports` reports, then waiting for the writer. Returns the writer's
    /// end of the channel, the index of each report as it returns, and the thread.
    fn reporting(
        reports: usize,
    ) -> (
        mpsc::UnboundedReceiver<WorkerMsg>,
        Receiver<usize>,
        JoinHandle<Ended>,
    ) {
        let (tx, rx) = mpsc::unbounded_channel();
        let (returned_tx, returned) = channel();
        let thread = std::thread::spawn(move || {
            let mut reporter = Reporter::new(tx);
            for index in 0..reports {
                if let Err(e) = reporter.report(&evaluation_event()) {
                    let error = Some((e.to_string(), false));
                    return Ended {
                        returned: index,
                        error,
                    };
                }
                let _ = returned_tx.send(index);
            }
            let error = reporter.wait_for_writer().err();
            Ended {
                returned: reports,
                error: error.map(|e| (e.to_string(), true)),
            }
        });
        (rx, returned, thread)
    }

    /// The next event's acknowledgement.
    fn next_ack(
        rx: &mut mpsc::UnboundedReceiver<WorkerMsg>,
    ) -> oneshot::Sender<Result<(), String>> {
        match rx.blocking_recv() {
            Some(WorkerMsg::Event(got, ack)) => {
                assert_eq!(got, evaluation_event());
                ack
            }
            Some(WorkerMsg::Done(_)) => panic!("a reporter sends no end"),
            None => panic!("the reporter ended before sending an event"),
        }
    }

    fn failed(returned: usize, message: &str, at_end: bool) -> Ended {
        Ended {
            returned,
            error: Some((format!("storing a run event failed: {message}"), at_end)),
        }
    }

    #[test]
    fn a_report_returns_before_its_event_is_stored() {
        let (mut rx, returned, thread) = reporting(1);
        let ack = next_ack(&mut rx);
        // The acknowledgement is still in hand: the report came back without it.
        assert_eq!(returned.recv_timeout(STUCK), Ok(0));
        // The run's end waits for it, and carries its failure.
        ack.send(Err("disk full".into())).unwrap();
        assert_eq!(thread.join().unwrap(), failed(1, "disk full", true));
    }

    #[test]
    fn the_next_report_waits_for_the_previous_event_and_fails_with_it() {
        let (mut rx, _, thread) = reporting(3);
        next_ack(&mut rx).send(Ok(())).unwrap();
        next_ack(&mut rx).send(Err("lease lost".into())).unwrap();
        // The second report returned; the third failed with the second's error.
        assert_eq!(thread.join().unwrap(), failed(2, "lease lost", false));
        assert!(
            rx.try_recv().is_err(),
            "the third event was never handed over"
        );
    }

    #[test]
    fn every_acknowledged_report_returns() {
        let (mut rx, _, thread) = reporting(3);
        for _ in 0..3 {
            next_ack(&mut rx).send(Ok(())).unwrap();
        }
        let ended = thread.join().unwrap();
        assert_eq!(
            ended,
            Ended {
                returned: 3,
                error: None
            }
        );
    }

    #[test]
    fn a_writer_that_drops_an_event_unanswered_fails_the_run() {
        let (mut rx, _, thread) = reporting(1);
        drop(next_ack(&mut rx));
        let ended = thread.join().unwrap();
        let (message, at_end) = ended.error.expect("the run's end fails");
        assert!(message.contains("stopped before storing"), "{message}");
        assert!(at_end);
    }

    #[test]
    fn report_fails_when_the_writer_is_gone() {
        let (tx, rx) = mpsc::unbounded_channel();
        drop(rx);
        let mut reporter = Reporter::new(tx);
        assert!(reporter.report(&evaluation_event()).is_err());
    }
}
