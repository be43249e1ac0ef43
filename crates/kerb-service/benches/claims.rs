//! Claim latency: 200 queued jobs, 3 workers (each with its own connection pool, as separate
//! processes would have) claiming and settling as fast as they can until the queue is empty;
//! p50/p99 of `claim_next` on SQLite and on PostgreSQL.
//!
//! cargo bench -p kerb-service --features testing --bench claims
//! (PostgreSQL from KERB_TEST_POSTGRES_URL, as for the tests; skipped without one.)

use kerb_service::jobs::{JobStatus, NewJob};
use kerb_service::store::{Lease, Store};
use kerb_service::testing::Scratch;
use std::time::{Duration, Instant};

const JOBS: usize = 200;
const WORKERS: usize = 3;

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let index = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[index].as_secs_f64() * 1000.0
}

async fn measure(url: &str) -> (Vec<Duration>, Duration) {
    let store = Store::connect(url).await.expect("store");
    let job = NewJob::parse(&serde_json::json!({"kind": "train", "episodes": 1})).unwrap();
    for i in 0..JOBS {
        store
            .insert_job(&format!("job-{i:04}"), &job)
            .await
            .unwrap();
    }
    let started = Instant::now();
    let mut workers = Vec::new();
    for w in 0..WORKERS {
        let store = Store::connect(url).await.expect("store");
        workers.push(tokio::spawn(async move {
            let owner = format!("worker-{w}");
            let mut latencies = Vec::new();
            loop {
                let t = Instant::now();
                let claimed = store
                    .claim_next(&owner, Duration::from_secs(30))
                    .await
                    .unwrap();
                latencies.push(t.elapsed());
                let Some(row) = claimed else { break };
                let lease = Lease::of(&row).unwrap();
                assert!(
                    store
                        .release(&row.id, &lease, JobStatus::Succeeded, None)
                        .await
                        .unwrap()
                );
            }
            latencies
        }));
    }
    let mut all = Vec::new();
    for worker in workers {
        all.extend(worker.await.unwrap());
    }
    let elapsed = started.elapsed();
    all.sort();
    (all, elapsed)
}

/// A fresh database of `backend`, if there is one.
async fn scratch(backend: &str) -> Option<(Scratch, String)> {
    match backend {
        "sqlite" => Some(Scratch::sqlite()),
        _ => Scratch::postgres("claims bench").await,
    }
}

#[tokio::main]
async fn main() {
    println!("backend   claims  p50_ms  p99_ms  max_ms  jobs_per_s");
    for backend in ["sqlite", "postgres"] {
        for _round in 0..3 {
            let Some((_db, url)) = scratch(backend).await else {
                break;
            };
            let (latencies, elapsed) = measure(&url).await;
            println!(
                "{backend:9} {:6}  {:6.2}  {:6.2}  {:6.2}  {:8.0}",
                latencies.len(),
                percentile(&latencies, 0.5),
                percentile(&latencies, 0.99),
                percentile(&latencies, 1.0),
                JOBS as f64 / elapsed.as_secs_f64()
            );
        }
    }
}
