//! Housekeeping of abandoned epochs, on SQLite with a local artifact directory and on
//! PostgreSQL with S3 (moto's server): an epoch's objects go once a newer epoch's `latest`
//! checkpoint is recorded, except those a row still names.
//!
//! A binary with its own `main` (`harness = false`): the S3 server's AWS variables must be set
//! before any thread exists, since the artifact store reads them from the environment. Run it
//! with `cargo test --release --test housekeeping` (`TEST_LOG=1` shows the service's log); PostgreSQL and moto are found as
//! `kerb_service::testing` says (skipped with a line on stderr when missing, unless
//! `KERB_REQUIRE_SERVICES` is set).

use kerb_agent::run::{CheckpointKind, CheckpointRecord};
use kerb_service::artifacts::{
    Artifacts, Removed, Stored, checkpoint_key, epoch_of_key, epoch_prefix, job_prefix,
    replay_gif_key, segment_key,
};
use kerb_service::jobs::{JobStatus, NewJob};
use kerb_service::scheduler::{Scheduler, SchedulerConfig, remove_abandoned_epochs};
use kerb_service::store::{Lease, Store};
use kerb_service::testing::{GatedRunner, Hold, S3Server, Scratch};
use serde_json::json;
use std::collections::BTreeSet;
use std::path::Path;
use std::time::{Duration, Instant};

const LEASE: Duration = Duration::from_secs(60);
/// How long a test waits for the scheduler before calling it stuck.
const STUCK: Duration = Duration::from_secs(300);

/// One database and artifact store pair to run the tests on.
struct Backend {
    name: &'static str,
    _db: Scratch,
    store: Store,
    artifacts: Artifacts,
    dir: tempfile::TempDir,
}

fn main() {
    // The service's log (the sweep's line among it) when `TEST_LOG` is set.
    if std::env::var_os("TEST_LOG").is_some() {
        tracing_subscriber::fmt().with_env_filter("info").init();
    }
    let s3 = S3Server::start("housekeeping (PostgreSQL + S3)");
    if let Some(s3) = &s3 {
        for (key, value) in s3.env() {
            // SAFETY: no other thread exists yet, so none reads the environment meanwhile.
            unsafe { std::env::set_var(key, value) };
        }
    }
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut passed = 0;
        for backend in backends(s3.as_ref()).await {
            the_sweep_removes_exactly_the_unreferenced_objects_of_older_epochs(&backend).await;
            passed += 1;
            a_resumed_run_removes_what_only_its_abandoned_epoch_held(&backend).await;
            passed += 1;
        }
        println!("test result: ok. {passed} passed");
    });
}

/// SQLite with a local directory always; PostgreSQL with S3 when both are there.
async fn backends(s3: Option<&S3Server>) -> Vec<Backend> {
    let dir = tempfile::tempdir().unwrap();
    let (db, url) = Scratch::sqlite();
    let local = dir.path().join("artifacts");
    let mut all = vec![Backend {
        name: "SQLite + local",
        _db: db,
        store: Store::connect(&url).await.unwrap(),
        artifacts: Artifacts::open(local.to_str().unwrap()).unwrap(),
        dir,
    }];
    let postgres = Scratch::postgres("housekeeping (PostgreSQL + S3)").await;
    if let (Some((db, url)), Some(s3)) = (postgres, s3) {
        all.push(Backend {
            name: "PostgreSQL + S3",
            _db: db,
            store: Store::connect(&url).await.unwrap(),
            artifacts: Artifacts::open(&s3.url("housekeeping")).unwrap(),
            dir: tempfile::tempdir().unwrap(),
        });
    }
    all
}

/// A short real training job: episodes of 30 frames, a periodic checkpoint every 2.
fn short_train(episodes: u64) -> NewJob {
    NewJob::parse(&json!({
        "kind": "train", "preset": "seed", "seed": 7, "episodes": episodes,
        "hyperparameters": {
            "max_episode_steps": 30, "batch_size": 4, "buffer_size": 512, "learning_starts": 8,
            "checkpoint_interval": 2
        }
    }))
    .unwrap()
}

/// Uploads `size` bytes under `key`.
async fn put(backend: &Backend, key: &str, size: usize) -> Stored {
    let local = backend.dir.path().join("upload.bin");
    std::fs::write(&local, vec![7u8; size]).unwrap();
    backend.artifacts.upload(&local, key).await.unwrap()
}

fn checkpoint(kind: CheckpointKind, episode: u64) -> CheckpointRecord {
    CheckpointRecord {
        kind,
        episode,
        global_step: 30 * episode,
        path: Path::new("unused.safetensors").to_path_buf(),
        eval_mean_return: None,
    }
}

async fn keys(artifacts: &Artifacts, prefix: &str) -> BTreeSet<String> {
    let listed = artifacts.list(prefix).await.unwrap();
    listed.into_iter().map(|object| object.key).collect()
}

async fn claim(store: &Store, owner: &str) -> Lease {
    Lease::of(&store.claim_next(owner, LEASE).await.unwrap().unwrap()).unwrap()
}

/// The sweep on objects and rows written by hand, as two runs would have left them: epoch 1
/// left two replay segments, a `best` checkpoint a row still names, its recorded
/// `latest` and one more it uploaded but never recorded; epoch 2 resumed.
async fn the_sweep_removes_exactly_the_unreferenced_objects_of_older_epochs(backend: &Backend) {
    let test = "the_sweep_removes_exactly_the_unreferenced_objects_of_older_epochs";
    let (store, artifacts) = (&backend.store, &backend.artifacts);
    let id = "sweep-job";
    store.insert_job(id, &short_train(10)).await.unwrap();
    let sweep = || remove_abandoned_epochs(store, artifacts, id);

    let first = claim(store, "w1").await;
    assert_eq!(first.epoch, 1);
    put(backend, &segment_key(id, 1, "episode_00000000.seg"), 100).await;
    put(backend, &segment_key(id, 1, "episode_00000001.seg"), 200).await;
    let best = put(backend, &checkpoint_key(id, 1, "best", 2), 50).await;
    store
        .record_checkpoint(id, &first, &checkpoint(CheckpointKind::Best, 2), &best)
        .await
        .unwrap();
    let latest = put(backend, &checkpoint_key(id, 1, "latest", 2), 300).await;
    store
        .record_checkpoint(id, &first, &checkpoint(CheckpointKind::Latest, 2), &latest)
        .await
        .unwrap();
    put(backend, &checkpoint_key(id, 1, "latest", 3), 400).await;
    // An evaluation's files and another job's keys lie outside this job's epochs.
    put(backend, &replay_gif_key(id), 10).await;
    put(
        backend,
        &segment_key("other-job", 1, "episode_00000000.seg"),
        20,
    )
    .await;
    assert_eq!(sweep().await.unwrap(), Removed::default(), "no older epoch");

    // Epoch 1 ends (here handed back, as at a shutdown; a killed worker's lease would expire
    // instead, which leaves its keys the same) and epoch 2 resumes the job.
    store
        .release(id, &first, JobStatus::Queued, None)
        .await
        .unwrap();
    let second = claim(store, "w2").await;
    assert_eq!(second.epoch, 2);
    put(backend, &segment_key(id, 2, "episode_00000000.seg"), 100).await;
    put(backend, &segment_key(id, 2, "episode_00000001.seg"), 200).await;
    assert_eq!(
        sweep().await.unwrap(),
        Removed::default(),
        "epoch 2 has not checkpointed yet: the job still resumes from epoch 1"
    );
    let newer = put(backend, &checkpoint_key(id, 2, "latest", 4), 300).await;
    store
        .record_checkpoint(id, &second, &checkpoint(CheckpointKind::Latest, 4), &newer)
        .await
        .unwrap();

    let started = Instant::now();
    let removed = sweep().await.unwrap();
    println!(
        "{test} [{}]: removed {} objects, {} bytes in {:?}",
        backend.name,
        removed.objects,
        removed.bytes,
        started.elapsed()
    );
    assert_eq!(
        removed,
        Removed {
            objects: 4,
            bytes: 100 + 200 + 300 + 400
        }
    );
    let left = keys(artifacts, &job_prefix(id)).await;
    let expected: BTreeSet<String> = [
        checkpoint_key(id, 1, "best", 2),
        segment_key(id, 2, "episode_00000000.seg"),
        segment_key(id, 2, "episode_00000001.seg"),
        checkpoint_key(id, 2, "latest", 4),
        replay_gif_key(id),
    ]
    .into();
    assert_eq!(left, expected, "[{}]", backend.name);
    assert_eq!(keys(artifacts, &job_prefix("other-job")).await.len(), 1);
    assert_eq!(
        sweep().await.unwrap(),
        Removed::default(),
        "nothing left to do"
    );
    println!("test {test} [{}] ... ok", backend.name);
}

/// The real scheduler and training loop: epoch 1 is held at episode 3 and cancelled, the job
/// is resumed, and epoch 2 trains it to the end. What epoch 1 left is gone but for the
/// checkpoints its rows still name.
async fn a_resumed_run_removes_what_only_its_abandoned_epoch_held(backend: &Backend) {
    let test = "a_resumed_run_removes_what_only_its_abandoned_epoch_held";
    let (store, artifacts) = (&backend.store, &backend.artifacts);
    let (runner, mut gate) = GatedRunner::new(Hold::AtEpisode(3));
    let config = SchedulerConfig {
        workers: 1,
        job_threads: 1,
        lease: LEASE,
        tick: Duration::from_secs(3600),
        data_dir: backend.dir.path().join("data"),
        artifacts: artifacts.clone(),
    };
    let scheduler = Scheduler::new(store.clone(), runner, config);
    let id = "resumed-job";
    let episodes = 8;
    store.insert_job(id, &short_train(episodes)).await.unwrap();
    let idle = || tokio::time::timeout(STUCK, scheduler.wait_idle());

    assert_eq!(scheduler.tick().await.unwrap(), [id]);
    assert_eq!(gate.reached().await, id, "epoch 1 is held at episode 3");
    store.request_cancel(id).await.unwrap().unwrap();
    assert!(scheduler.tick().await.unwrap().is_empty());
    gate.open();
    idle().await.unwrap();
    assert_eq!(
        store.job(id).await.unwrap().unwrap().status,
        JobStatus::Cancelled
    );
    let abandoned = keys(artifacts, &epoch_prefix(id, 1)).await;
    let segments = abandoned.iter().filter(|k| k.contains("/replay/")).count();
    assert!(segments > 0, "epoch 1 left its replay log: {abandoned:?}");

    store.resume(id).await.unwrap().unwrap();
    assert_eq!(scheduler.tick().await.unwrap(), [id]);
    idle().await.unwrap();
    let row = store.job(id).await.unwrap().unwrap();
    assert_eq!(
        (row.status, row.episodes_done, row.attempts),
        (JobStatus::Succeeded, episodes as i64, 2)
    );
    let episodes_stored: Vec<u64> = (store.episodes(id).await.unwrap().iter())
        .map(|e| e.episode)
        .collect();
    assert_eq!(episodes_stored, (0..episodes).collect::<Vec<_>>());

    let named = store.artifact_references(id).await.unwrap().keys;
    let left = keys(artifacts, &job_prefix(id)).await;
    let missing: Vec<&String> = named.difference(&left).collect();
    assert!(
        missing.is_empty(),
        "objects rows name are gone: {missing:?}"
    );
    let of_epoch_1 = |keys: &BTreeSet<String>| -> BTreeSet<String> {
        (keys.iter())
            .filter(|key| epoch_of_key(key).is_some_and(|(_, epoch)| epoch == 1))
            .cloned()
            .collect()
    };
    let kept = of_epoch_1(&left);
    assert_eq!(
        kept,
        of_epoch_1(&named),
        "epoch 1 keeps only what rows name"
    );
    assert!(
        !kept.is_empty(),
        "epoch 1's periodic checkpoints are still named"
    );
    println!(
        "{test} [{}]: epoch 1 left {} objects ({segments} replay segments); {} remain, all named by rows",
        backend.name,
        abandoned.len(),
        kept.len()
    );
    assert_eq!(
        remove_abandoned_epochs(store, artifacts, id).await.unwrap(),
        Removed::default(),
        "the run's own sweep left nothing to do"
    );
    println!("test {test} [{}] ... ok", backend.name);
}
