//! What happens to a job, as the scheduler broadcasts it and the SSE stream sends it: the
//! events, the checkpoint notice they carry (no server paths), and the cursor that orders a
//! job's history and gives every event its SSE id.

use super::jobs::JobStatus;
use super::store::CheckpointRow;
use kerb_agent::run;
use kerb_agent::run::events::EvaluationRecord;
use serde::Serialize;

/// Something that happened to a job, as broadcast to SSE subscribers.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum JobEvent {
    /// The job changed state.
    Status {
        /// Job.
        job_id: String,
        /// New state.
        status: JobStatus,
    },
    /// An episode finished and was stored.
    Episode {
        /// Job.
        job_id: String,
        /// The episode.
        record: run::EpisodeRecord,
    },
    /// A checkpoint was written and recorded.
    Checkpoint {
        /// Job.
        job_id: String,
        /// Id for `GET /v1/checkpoints/{id}`.
        checkpoint_id: String,
        /// The checkpoint.
        record: CheckpointNotice,
    },
    /// An evaluation finished.
    Evaluation {
        /// Job.
        job_id: String,
        /// The evaluation.
        record: EvaluationRecord,
    },
}

/// A written checkpoint as subscribers see it: where to download it, never the server's file
/// path (meaningless to a client on another machine, and a leak).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckpointNotice {
    /// Slot.
    pub kind: run::CheckpointKind,
    /// Episodes completed when it was written.
    pub episode: u64,
    /// Total env frames at that point.
    pub global_step: u64,
    /// Mean evaluation return measured with it, if any.
    pub eval_mean_return: Option<f64>,
    /// `GET` this to download the file.
    pub download: String,
}

impl CheckpointNotice {
    /// The notice of a checkpoint just recorded under `checkpoint_id`.
    pub fn new(checkpoint_id: &str, record: &run::CheckpointRecord) -> Self {
        CheckpointNotice {
            kind: record.kind,
            episode: record.episode,
            global_step: record.global_step,
            eval_mean_return: record.eval_mean_return,
            download: download_path(checkpoint_id),
        }
    }

    /// The notice of a stored checkpoint.
    pub fn of_row(row: &CheckpointRow) -> Self {
        CheckpointNotice {
            kind: row.kind,
            episode: row.episode as u64,
            global_step: row.global_step as u64,
            eval_mean_return: row.eval_mean_return,
            download: download_path(&row.id),
        }
    }
}

fn download_path(checkpoint_id: &str) -> String {
    format!("/v1/checkpoints/{checkpoint_id}")
}

/// Where an event stands in its job's history, as its SSE id `position.rank`: the episodes
/// completed when it happened, then its order among the events of that moment (the episode
/// that completed them, its evaluation, then the checkpoints by slot). The stored rows give
/// every event the same cursor again, so a stream can resume after any id.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct EventCursor {
    /// Episodes completed.
    pub position: u64,
    /// Order at that position.
    pub rank: u8,
}

impl EventCursor {
    /// The highest rank: the `distilled` checkpoint's, the last a run writes.
    pub const MAX_RANK: u8 = 5;
}

impl std::fmt::Display for EventCursor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.position, self.rank)
    }
}

impl std::str::FromStr for EventCursor {
    type Err = String;

    /// Exactly what the ids look like: 1 to 19 digits, a dot, a rank 0 to 4.
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let refused = || format!("`{text}` is not an event id (`<episodes>.<rank>`)");
        let (position, rank) = text.split_once('.').ok_or_else(refused)?;
        let digits = |s: &str, most: usize| {
            (1..=most).contains(&s.len()) && s.bytes().all(|b| b.is_ascii_digit())
        };
        if !digits(position, 19) || !digits(rank, 1) {
            return Err(refused());
        }
        let rank: u8 = rank.parse().map_err(|_| refused())?;
        if rank > EventCursor::MAX_RANK {
            return Err(refused());
        }
        Ok(EventCursor {
            position: position.parse().map_err(|_| refused())?,
            rank,
        })
    }
}

impl JobEvent {
    /// The job it is about.
    pub fn job_id(&self) -> &str {
        match self {
            JobEvent::Status { job_id, .. }
            | JobEvent::Episode { job_id, .. }
            | JobEvent::Checkpoint { job_id, .. }
            | JobEvent::Evaluation { job_id, .. } => job_id,
        }
    }

    /// The SSE event name.
    pub fn name(&self) -> &'static str {
        match self {
            JobEvent::Status { .. } => "status",
            JobEvent::Episode { .. } => "episode",
            JobEvent::Checkpoint { .. } => "checkpoint",
            JobEvent::Evaluation { .. } => "evaluation",
        }
    }

    /// Its place in the job's history; `None` for status changes, which are state, not
    /// history (a stream sends the current status on every connection).
    pub fn cursor(&self) -> Option<EventCursor> {
        let at = |position: u64, rank: u8| Some(EventCursor { position, rank });
        match self {
            JobEvent::Status { .. } => None,
            JobEvent::Episode { record, .. } => at(record.episode + 1, 0),
            JobEvent::Evaluation { record, .. } => at(record.episode, 1),
            JobEvent::Checkpoint { record, .. } => at(
                record.episode,
                match record.kind {
                    run::CheckpointKind::Latest => 2,
                    run::CheckpointKind::Periodic => 3,
                    run::CheckpointKind::Best => 4,
                    run::CheckpointKind::Distilled => EventCursor::MAX_RANK,
                },
            ),
        }
    }

    /// Whether the job will send nothing more.
    pub fn is_final(&self) -> bool {
        matches!(self, JobEvent::Status { status, .. } if status.is_finished())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn event_ids_round_trip_and_order_by_history() {
        let id = |position, rank| EventCursor { position, rank };
        for cursor in [id(0, 0), id(12, 3), id(u64::MAX / 2, 5)] {
            assert_eq!(cursor.to_string().parse::<EventCursor>(), Ok(cursor));
        }
        for bad in [
            "",
            "1",
            "1.",
            ".1",
            "1.6",
            "1.10",
            "-1.0",
            "1.0.0",
            "x.0",
            "12345678901234567890.0",
        ] {
            assert!(bad.parse::<EventCursor>().is_err(), "{bad}");
        }
        assert!(id(3, 4) < id(4, 0) && id(4, 0) < id(4, 1));
    }
}
