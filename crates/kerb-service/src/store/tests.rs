//! The store's tests, each run on every backend available: SQLite always, PostgreSQL when a
//! server answers (see [`crate::testing`]).

use super::*;
use crate::jobs::{CheckpointSlot, CheckpointWhich};
use crate::testing::{Scratch, stores};
use kerb_agent::run::{CheckpointKind, CheckpointRecord, EpisodeRecord};
use serde_json::json;

const LEASE: Duration = Duration::from_secs(30);

fn train_job(priority: i64) -> NewJob {
    let mut job = NewJob::parse(&json!({"kind": "train", "episodes": 2})).unwrap();
    job.priority = priority;
    job
}

fn episode(n: u64, ret: f64) -> EpisodeRecord {
    EpisodeRecord {
        episode: n,
        seed: n,
        steps: 10,
        decisions: 5,
        episodic_return: ret,
        clipped_return: None,
        tiles_visited: 1,
        total_tiles: 300,
        exploration_rate: 0.5,
        td_loss: Some(0.1),
        q_values: None,
        global_step: 10 * (n + 1),
        wall_time_s: 0.5,
        end_reason: "truncated".into(),
    }
}

/// Inserts job `id` and claims it for `owner`.
async fn claimed(store: &Store, id: &str, owner: &str, lease: Duration) -> Lease {
    store.insert_job(id, &train_job(0)).await.unwrap();
    let row = store.claim_next(owner, lease).await.unwrap().unwrap();
    assert_eq!(row.id, id);
    Lease::of(&row).unwrap()
}

#[tokio::test]
async fn claims_follow_priority_then_fifo_and_are_exclusive() {
    for (_db, store) in stores("claims_follow_priority_then_fifo_and_are_exclusive").await {
        for (id, p) in [("a", 0), ("b", 5), ("c", 0)] {
            store.insert_job(id, &train_job(p)).await.unwrap();
        }
        let rows: Vec<JobRow> = [
            store.claim_next("w1", LEASE).await.unwrap(),
            store.claim_next("w2", LEASE).await.unwrap(),
            store.claim_next("w1", LEASE).await.unwrap(),
        ]
        .into_iter()
        .map(Option::unwrap)
        .collect();
        let order: Vec<&str> = rows.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(order, ["b", "a", "c"], "{:?}", store.backend());
        assert!(store.claim_next("w1", LEASE).await.unwrap().is_none());
        let a = Lease::of(&rows[1]).unwrap();
        assert_eq!(
            a,
            Lease {
                owner: "w2".into(),
                epoch: 1
            }
        );
        let impostor = Lease {
            owner: "w1".into(),
            ..a.clone()
        };
        assert!(!store.heartbeat("a", &impostor, LEASE).await.unwrap());
        assert!(store.heartbeat("a", &a, LEASE).await.unwrap());
    }
}

#[tokio::test]
async fn concurrent_claims_never_share_a_job() {
    for (_db, store) in stores("concurrent_claims_never_share_a_job").await {
        for i in 0..24 {
            store
                .insert_job(&format!("j{i:02}"), &train_job(0))
                .await
                .unwrap();
        }
        let claimers = (0..6).map(|w| {
            let store = store.clone();
            tokio::spawn(async move {
                let mut got = Vec::new();
                while let Some(row) = store.claim_next(&format!("w{w}"), LEASE).await.unwrap() {
                    got.push(row.id);
                }
                got
            })
        });
        let mut all: Vec<String> = Vec::new();
        for claimer in claimers {
            all.extend(claimer.await.unwrap());
        }
        all.sort();
        let expected: Vec<String> = (0..24).map(|i| format!("j{i:02}")).collect();
        assert_eq!(
            all,
            expected,
            "{:?}: each job claimed once",
            store.backend()
        );
    }
}

#[tokio::test]
async fn expired_leases_are_reclaimed_fenced_and_recorded() {
    for (_db, store) in stores("expired_leases_are_reclaimed_fenced_and_recorded").await {
        let dead = claimed(&store, "a", "dead", Duration::from_millis(1)).await;
        tokio::time::sleep(Duration::from_millis(20)).await;
        // Expired but not yet reclaimed: already refused, and not revived by a heartbeat.
        assert!(!store.heartbeat("a", &dead, LEASE).await.unwrap());
        let refused = store.upsert_episode("a", &dead, &episode(0, 1.0)).await;
        assert!(
            matches!(refused, Err(StoreError::LeaseLost { epoch: 1, .. })),
            "{refused:?}"
        );
        assert_eq!(store.reclaim_expired().await.unwrap(), ["a"]);
        let row = store.claim_next("w2", LEASE).await.unwrap().unwrap();
        assert_eq!(
            (row.attempts, row.lease_epoch, row.lease_owner.as_deref()),
            (2, 2, Some("w2"))
        );
        let live = Lease::of(&row).unwrap();
        // The dead worker can write nothing any more: no episode, checkpoint, evaluation or
        // status, even under its own name.
        assert!(matches!(
            store.upsert_episode("a", &dead, &episode(0, 1.0)).await,
            Err(StoreError::LeaseLost { .. })
        ));
        let record = CheckpointRecord {
            kind: CheckpointKind::Latest,
            episode: 1,
            global_step: 10,
            path: "nowhere".into(),
            eval_mean_return: None,
        };
        let stored = crate::artifacts::Stored {
            key: "k".into(),
            size: 5,
        };
        assert!(matches!(
            store.record_checkpoint("a", &dead, &record, &stored).await,
            Err(StoreError::LeaseLost { .. })
        ));
        let evaluation = kerb_agent::run::events::EvaluationRecord {
            episode: 1,
            rules: kerb_agent::run::EpisodeRules::Standard,
            summary: kerb_agent::run::ReturnSummary::of(&[1.0]).unwrap(),
        };
        assert!(matches!(
            store.upsert_evaluation("a", &dead, &evaluation).await,
            Err(StoreError::LeaseLost { .. })
        ));
        assert!(
            !store
                .release("a", &dead, JobStatus::Succeeded, None)
                .await
                .unwrap()
        );
        assert!(store.episodes("a").await.unwrap().is_empty());
        assert!(store.checkpoints("a").await.unwrap().is_empty());
        // The live one can.
        store
            .upsert_episode("a", &live, &episode(0, 2.0))
            .await
            .unwrap();
        assert!(
            store
                .release("a", &live, JobStatus::Succeeded, None)
                .await
                .unwrap()
        );
        let claims = store.claims("a").await.unwrap();
        let summary: Vec<(i64, &str, Option<&str>)> = claims
            .iter()
            .map(|c| (c.epoch, c.owner.as_str(), c.outcome.as_deref()))
            .collect();
        assert_eq!(
            summary,
            [(1, "dead", Some("expired")), (2, "w2", Some("succeeded"))]
        );
        assert!(claims[0].ended_at.as_deref() <= Some(claims[1].claimed_at.as_str()));
    }
}

#[tokio::test]
async fn episodes_are_stored_once_and_progress_follows() {
    for (_db, store) in stores("episodes_are_stored_once_and_progress_follows").await {
        let lease = claimed(&store, "a", "w", LEASE).await;
        store
            .upsert_episode("a", &lease, &episode(0, 1.0))
            .await
            .unwrap();
        store
            .upsert_episode("a", &lease, &episode(1, 5.0))
            .await
            .unwrap();
        store
            .upsert_episode("a", &lease, &episode(1, 3.0))
            .await
            .unwrap();
        let eps = store.episodes("a").await.unwrap();
        assert_eq!(eps, [episode(0, 1.0), episode(1, 3.0)]);
        assert_eq!(
            store.episodes_from("a", 1).await.unwrap(),
            [episode(1, 3.0)]
        );
        let row = store.job("a").await.unwrap().unwrap();
        assert_eq!((row.episodes_done, row.best_return), (2, Some(3.0)));
        let pace = store.recent_pace("a", 10).await.unwrap();
        assert_eq!((pace.steps, pace.seconds, pace.episodes), (20.0, 1.0, 2.0));
        let totals = store.totals().await.unwrap();
        assert_eq!((totals.episodes, totals.env_steps), (2, 20));
    }
}

#[tokio::test]
async fn submission_ids_are_idempotent() {
    for (_db, store) in stores("submission_ids_are_idempotent").await {
        let mut job = train_job(0);
        job.submission_id = Some("s".into());
        assert!(matches!(
            store.insert_job("a", &job).await.unwrap(),
            Inserted::Created(_)
        ));
        assert!(
            matches!(store.insert_job("b", &job).await.unwrap(), Inserted::Existing(r) if r.id == "a")
        );
        job.request = json!({"kind": "train", "episodes": 9});
        assert!(matches!(
            store.insert_job("c", &job).await.unwrap(),
            Inserted::Conflict(_)
        ));
    }
}

#[tokio::test]
async fn listing_pages_newest_first_with_filters() {
    for (_db, store) in stores("listing_pages_newest_first_with_filters").await {
        for id in ["a", "b", "c"] {
            store.insert_job(id, &train_job(0)).await.unwrap();
        }
        store.request_cancel("b").await.unwrap();
        let ids = |rows: Option<Vec<JobRow>>| -> Vec<String> {
            rows.unwrap().into_iter().map(|r| r.id).collect()
        };
        let all = store.list_jobs(None, None, 10, None).await.unwrap();
        assert_eq!(ids(all), ["c", "b", "a"]);
        let page = store.list_jobs(None, None, 10, Some("c")).await.unwrap();
        assert_eq!(ids(page), ["b", "a"]);
        let queued = store.list_jobs(Some(JobStatus::Queued), Some(JobKind::Train), 10, None);
        assert_eq!(ids(queued.await.unwrap()), ["c", "a"]);
        assert!(
            store
                .list_jobs(None, None, 10, Some("zz"))
                .await
                .unwrap()
                .is_none()
        );
    }
}

#[tokio::test]
async fn cancel_resume_and_delete_respect_state() {
    for (_db, store) in stores("cancel_resume_and_delete_respect_state").await {
        store.insert_job("a", &train_job(0)).await.unwrap();
        let row = store.request_cancel("a").await.unwrap().unwrap();
        assert_eq!(row.status, JobStatus::Cancelled);
        assert!(store.request_cancel("a").await.unwrap().is_none());
        assert_eq!(
            store.resume("a").await.unwrap().unwrap().status,
            JobStatus::Queued
        );
        assert!(!store.delete_finished("a").await.unwrap());
        store.request_cancel("a").await.unwrap();
        assert!(store.delete_finished("a").await.unwrap());
        assert!(store.job("a").await.unwrap().is_none());
    }
}

#[tokio::test]
async fn latest_checkpoint_rows_are_replaced() {
    for (_db, store) in stores("latest_checkpoint_rows_are_replaced").await {
        let lease = claimed(&store, "a", "w", LEASE).await;
        let mut replaced = Vec::new();
        for episode in [1, 2] {
            let record = CheckpointRecord {
                kind: CheckpointKind::Latest,
                episode,
                global_step: 10,
                path: "latest.safetensors".into(),
                eval_mean_return: None,
            };
            let stored = crate::artifacts::Stored {
                key: format!("latest-{episode}"),
                size: 5,
            };
            replaced = store
                .record_checkpoint("a", &lease, &record, &stored)
                .await
                .unwrap()
                .1;
        }
        assert_eq!(replaced, ["latest-1"]);
        let rows = store.checkpoints("a").await.unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(
            (rows[0].episode, rows[0].size_bytes, rows[0].path.as_str()),
            (2, 5, "latest-2")
        );
        let found = store
            .find_checkpoint("a", &CheckpointWhich::Slot(CheckpointSlot::Latest))
            .await
            .unwrap();
        assert_eq!(found.map(|r| r.id), Some(rows[0].id.clone()));
        assert!(store.ready().await.unwrap());
    }
}

#[tokio::test]
async fn bad_urls_fail_at_once_with_the_cause() {
    let unsupported = Store::connect("mysql://root@127.0.0.1/test")
        .await
        .unwrap_err();
    assert!(
        matches!(unsupported, StoreError::UnsupportedUrl(_)),
        "{unsupported}"
    );
    // Nothing listens on port 1: refused at once, not after a hang.
    let started = std::time::Instant::now();
    let refused = Store::connect("postgres://kerb:secret@127.0.0.1:1/kerb")
        .await
        .unwrap_err();
    assert!(
        started.elapsed() < CONNECT_TIMEOUT + Duration::from_secs(2),
        "{refused}"
    );
    let (_db, url) = Scratch::sqlite();
    assert!(
        Store::connect(&url).await.is_ok(),
        "a missing SQLite file is created"
    );
}

/// A worker frozen inside a transaction (SIGSTOP between the fence and the commit) holds its
/// job's row lock: another worker's reclaim passes over the row instead of waiting on it, and
/// the server ends the frozen transaction after the idle timeout, so the job comes back.
#[tokio::test]
async fn a_transaction_left_open_stalls_nobody() {
    let test = "a_transaction_left_open_stalls_nobody";
    let Some((_db, url)) = Scratch::postgres(test).await else {
        return;
    };
    let (alive, frozen) = (
        Store::connect(&url).await.unwrap(),
        Store::connect(&url).await.unwrap(),
    );
    claimed(&frozen, "held", "w1", Duration::from_millis(1)).await;
    let mut open = frozen.pool.begin().await.unwrap();
    sqlx::query("SELECT id FROM jobs WHERE id = 'held' FOR UPDATE")
        .fetch_all(&mut *open)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(10)).await;

    let passed = tokio::time::timeout(Duration::from_secs(2), alive.reclaim_expired()).await;
    assert_eq!(
        passed.expect("reclaim does not wait").unwrap(),
        Vec::<String>::new()
    );
    tokio::time::sleep(IDLE_IN_TRANSACTION_TIMEOUT + Duration::from_millis(500)).await;
    assert_eq!(alive.reclaim_expired().await.unwrap(), ["held"]);
    let row = alive.claim_next("w2", LEASE).await.unwrap().unwrap();
    assert_eq!((row.id.as_str(), row.lease_epoch), ("held", 2));
    assert!(
        sqlx::query("SELECT 1").execute(&mut *open).await.is_err(),
        "the server ended the frozen session"
    );
}

/// Whether a stored time reads in the one format callers see: fixed-width UTC with
/// milliseconds (`2026-12-24T06:33:47.123Z`).
fn is_stored_time(t: &str) -> bool {
    let shape = t.len() == 24
        && t.char_indices().all(|(i, c)| match i {
            4 | 7 => c == '-',
            10 => c == 'T',
            13 | 16 => c == ':',
            19 => c == '.',
            23 => c == 'Z',
            _ => c.is_ascii_digit(),
        });
    shape && chrono::DateTime::parse_from_rfc3339(t).is_ok()
}

/// Times come from the database, in one format on both backends, and a lease is the
/// database's now plus its length, to the millisecond.
#[tokio::test]
async fn times_are_the_databases_in_one_format() {
    for (_db, store) in stores("times_are_the_databases_in_one_format").await {
        let lease = claimed(&store, "a", "w", LEASE).await;
        assert!(store.heartbeat("a", &lease, LEASE).await.unwrap());
        store
            .upsert_episode("a", &lease, &episode(0, 1.0))
            .await
            .unwrap();
        let row = store.job("a").await.unwrap().unwrap();
        let claim = &store.claims("a").await.unwrap()[0];
        let times = [
            Some(&row.created_at),
            Some(&row.updated_at),
            Some(&row.queued_at),
            row.started_at.as_ref(),
            row.heartbeat_at.as_ref(),
            row.lease_expires_at.as_ref(),
            Some(&claim.claimed_at),
        ];
        for t in times {
            let t = t.expect("set");
            assert!(is_stored_time(t), "{:?}: {t}", store.backend());
        }
        let at = |t: &Option<String>| chrono::DateTime::parse_from_rfc3339(t.as_deref().unwrap());
        let length = at(&row.lease_expires_at).unwrap() - at(&row.heartbeat_at).unwrap();
        assert_eq!(
            length.num_milliseconds(),
            LEASE.as_millis() as i64,
            "{:?}",
            store.backend()
        );
        assert!(row.created_at <= claim.claimed_at && claim.claimed_at <= row.updated_at);
    }
}

/// Every timestamp column is named `*_at`, and every `*_at` column is a timestamp: what
/// [`Backend::columns`] relies on to read them. On PostgreSQL they are `timestamptz`.
#[tokio::test]
async fn timestamp_columns_are_the_ones_named_at() {
    let test = "timestamp_columns_are_the_ones_named_at";
    let Some((_db, url)) = Scratch::postgres(test).await else {
        return;
    };
    let store = Store::connect(&url).await.unwrap();
    let columns: Vec<(String, String, String)> = sqlx::query_as(
        "SELECT table_name::text, column_name::text, data_type::text \
         FROM information_schema.columns WHERE table_schema = 'public' \
           AND table_name <> '_sqlx_migrations'",
    )
    .fetch_all(&store.pool)
    .await
    .unwrap();
    let mismatched: Vec<_> = columns
        .iter()
        .filter(|(_, column, kind)| column.ends_with("_at") != (kind == "timestamp with time zone"))
        .collect();
    assert!(mismatched.is_empty(), "{mismatched:?}");
    assert!(
        columns
            .iter()
            .any(|(t, c, _)| t == "claims" && c == "ended_at")
    );
}

/// The migration to `timestamptz` keeps every row of the schema before it: a database holding
/// a job mid-lease, its claim, an episode, a checkpoint, an evaluation and an experiment, all
/// with text times, reads the same times after it, and its leases compare as times.
#[tokio::test]
async fn the_timestamptz_migration_keeps_existing_rows() {
    let test = "the_timestamptz_migration_keeps_existing_rows";
    let Some((_db, url)) = Scratch::postgres(test).await else {
        return;
    };
    let migrator = Backend::Postgres.migrator();
    let before = {
        let versions: Vec<i64> = migrator.iter().map(|m| m.version).collect();
        let at = versions.iter().position(|&v| v == 20261224120000);
        versions[at.expect("the migration under test is there") - 1]
    };
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(&url).await.unwrap();
    migrator.run_to(before, &pool).await.unwrap();
    // Rows as the previous release wrote them. Job `held` has a lease that runs out in 2100;
    // job `lapsed` one that ran out in 2020.
    let (past, future) = ("2020-01-02T03:04:05.678Z", "2100-01-02T03:04:05.006Z");
    for (id, seq, expires) in [("held", 1, future), ("lapsed", 2, past)] {
        sqlx::query(
            "INSERT INTO jobs (id, seq, kind, status, request, settings, seed, total_episodes, \
               lease_owner, lease_expires_at, heartbeat_at, attempts, lease_epoch, queued_at, \
               started_at, created_at, updated_at, experiment_id) \
             VALUES ($1, $2, 'train', 'running', '{}', '{}', 0, 2, 'w', $3, $4, 1, 1, $4, $4, \
               $4, $4, 'e')",
        )
        .bind(id)
        .bind(seq)
        .bind(expires)
        .bind(past)
        .execute(&pool)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO claims (job_id, epoch, owner, claimed_at) VALUES ($1, 1, 'w', $2)",
        )
        .bind(id)
        .bind(past)
        .execute(&pool)
        .await
        .unwrap();
    }
    // The rows a job leaves, each written at `past`.
    for statement in [
        "INSERT INTO episodes (job_id, episode, seed, steps, decisions, episodic_return, \
           tiles_visited, total_tiles, exploration_rate, global_step, wall_time_s, end_reason, \
           lease_epoch, created_at, updated_at) \
         VALUES ('held', 0, 0, 10, 5, 1.5, 1, 300, 0.5, 10, 0.5, 'truncated', 1, $1, $1)",
        "INSERT INTO checkpoints (id, job_id, kind, episode, global_step, path, size_bytes, \
           lease_epoch, created_at, updated_at) \
         VALUES ('c', 'held', 'latest', 1, 10, 'k', 5, 1, $1, $1)",
        "INSERT INTO evaluations (job_id, episode, rules, count, max_return, min_return, \
           mean_return, std_return, variance_return, lease_epoch, created_at, updated_at) \
         VALUES ('held', 1, 'standard', 1, 1, 1, 1, 0, 0, 1, $1, $1)",
        "INSERT INTO experiments (id, name, spec, created_at, updated_at) \
         VALUES ('e', 'x', '{}', $1, $1)",
    ] {
        sqlx::query(statement)
            .bind(past)
            .execute(&pool)
            .await
            .unwrap();
    }
    pool.close().await;

    let store = Store::connect(&url).await.unwrap();
    let held = store.job("held").await.unwrap().unwrap();
    assert_eq!(held.lease_expires_at.as_deref(), Some(future));
    assert_eq!(
        (held.heartbeat_at.as_deref(), held.started_at.as_deref()),
        (Some(past), Some(past))
    );
    assert_eq!(
        [&held.queued_at, &held.created_at, &held.updated_at],
        [past; 3]
    );
    assert_eq!(store.claims("held").await.unwrap()[0].claimed_at, past);
    assert_eq!(store.checkpoints("held").await.unwrap()[0].created_at, past);
    assert_eq!(
        store.experiment("e").await.unwrap().unwrap().created_at,
        past
    );
    assert_eq!(store.episodes("held").await.unwrap().len(), 1);
    assert_eq!(store.evaluations("held").await.unwrap().len(), 1);
    // The old leases are times now: the lapsed one is reclaimed, ending its claim when it
    // expired; the held one is still held, and its holder's heartbeat extends it.
    assert_eq!(store.reclaim_expired().await.unwrap(), ["lapsed"]);
    let lapsed = &store.claims("lapsed").await.unwrap()[0];
    assert_eq!(
        (lapsed.outcome.as_deref(), lapsed.ended_at.as_deref()),
        (Some("expired"), Some(past))
    );
    let holder = Lease {
        owner: "w".into(),
        epoch: 1,
    };
    assert!(store.heartbeat("held", &holder, LEASE).await.unwrap());
    let beaten = store.job("held").await.unwrap().unwrap();
    assert!(beaten.heartbeat_at.as_deref() > Some(past));
    assert!(beaten.lease_expires_at.as_deref() < Some(future));
}

/// A distilled student is a checkpoint of its own slot: found by that slot, replaced by the
/// next one, and never what an episode number names (the periodic checkpoint of that episode
/// is).
#[tokio::test]
async fn a_distilled_checkpoint_has_its_own_slot() {
    for (_db, store) in stores("a_distilled_checkpoint_has_its_own_slot").await {
        let lease = claimed(&store, "a", "w", LEASE).await;
        let record = |kind, path: &str| CheckpointRecord {
            kind,
            episode: 4,
            global_step: 40,
            path: path.into(),
            eval_mean_return: Some(1.5),
        };
        let stored = |key: &str| crate::artifacts::Stored {
            key: key.into(),
            size: 5,
        };
        let periodic = record(CheckpointKind::Periodic, "p");
        store
            .record_checkpoint("a", &lease, &periodic, &stored("periodic"))
            .await
            .unwrap();
        for key in ["first", "second"] {
            let student = record(CheckpointKind::Distilled, key);
            let (_, replaced) = store
                .record_checkpoint("a", &lease, &student, &stored(key))
                .await
                .unwrap();
            assert_eq!(replaced.is_empty(), key == "first", "{:?}", store.backend());
        }
        let find = |which| {
            let store = &store;
            async move { store.find_checkpoint("a", &which).await.unwrap().unwrap() }
        };
        let distilled = find(CheckpointWhich::Slot(CheckpointSlot::Distilled)).await;
        assert_eq!(
            (distilled.kind, distilled.path.as_str()),
            (CheckpointKind::Distilled, "second")
        );
        assert_eq!(find(CheckpointWhich::Episode(4)).await.path, "periodic");
        assert_eq!(store.checkpoints("a").await.unwrap().len(), 2);
    }
}
