//! Network faults under a real fleet (issue 37, item 2): `kerb worker`s each in a network
//! namespace of the test's own, reaching a private PostgreSQL and a moto S3 server through a
//! link the test controls (`tests/common/netlab.rs`: TUN devices, as this kernel has no
//! netem) and relays on the services' address (`tests/common/relay.rs`); an API-only
//! `kerb serve` beside the test. The faults:
//!
//! - 100 ms each way (200 ms a round trip) and 5 % loss each way on every worker's link, with
//!   one worker killed an episode into its job, so that the job resumes across that network;
//! - one worker partitioned from the database for 30 s: its job moves once its lease ends,
//!   and once the partition heals the old holder writes nothing (fenced);
//! - the PostgreSQL server restarted mid-run;
//! - the S3 server down for 30 s (connections refused, open ones cut): uploads and downloads
//!   wait and retry with backoff, and no job fails.
//!
//! Each: every job succeeds, every episode is stored once, and the rows equal those of the
//! same training run with no fault (`kerb train`) row for row. Each case prints what it saw
//! (times to recover, packets dropped). The cases run one at a time, so that their timings
//! are their own. Needs root, `ip`, `/dev/net/tun`, PostgreSQL's programs and moto: skipped,
//! and said so, without, unless `KERB_REQUIRE_SERVICES` is set.

#[path = "common/csv_rows.rs"]
mod csv_rows;
// Shared with tests/chaos.rs, which uses only part of each.
#[allow(dead_code)]
#[path = "common/fleet.rs"]
mod fleet;
#[path = "common/fleet_http.rs"]
mod fleet_http;
#[allow(dead_code)]
#[path = "common/netlab.rs"]
mod netlab;
#[allow(dead_code)]
#[path = "common/relay.rs"]
mod relay;
#[allow(dead_code)]
#[path = "common/seeded.rs"]
mod seeded;

use fleet::{Member, Services, Settings, assert_rows_equal, owner_pid, reference_rows};
use fleet_http::{assert_each_episode_once, submit, tiny_training, wait_all_succeeded, wait_until};
use kerb_service::jobs::JobStatus;
use kerb_service::store::{Backend, Store};
use netlab::{Impairment, Link};
use serde_json::{Value, json};
use sqlx::Row;
use std::collections::{BTreeSet, HashMap};
use std::time::{Duration, Instant};

/// One case at a time: each starts a fleet of its own, and on two cores two at once would
/// time each other.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A fleet of workers behind links, its services and its API, and the test's own handles.
struct Lab {
    // Fields drop in order: the processes before the services and links they use.
    api: Member,
    workers: Vec<Member>,
    services: Services,
    links: Vec<Link>,
    store: Store,
    pool: sqlx::AnyPool,
    client: reqwest::Client,
}

impl Lab {
    /// `workers` workers, each behind a link doing `impairment` from the start; `None` (said
    /// on stderr) when the machine cannot make namespaces or lacks a service.
    async fn start(
        test: &str,
        workers: usize,
        settings: &Settings,
        impairment: Impairment,
    ) -> Option<Lab> {
        let mut links = Vec::new();
        for seed in 0..workers as u64 {
            let link = Link::create(test, seed)?;
            link.set(impairment.clone());
            links.push(link);
        }
        let services = Services::start_relayed(test)?;
        let api = Member::api(&services, settings);
        let workers = links
            .iter()
            .map(|link| Member::worker(&services, Some(link), settings))
            .collect();
        let url = services.database_url(false);
        Some(Lab {
            api,
            workers,
            store: Store::connect(&url).await.unwrap(),
            pool: sqlx::AnyPool::connect(&url).await.unwrap(),
            services,
            links,
            client: reqwest::Client::new(),
        })
    }

    async fn submit(&self, job: &Value) -> String {
        submit(&self.client, &self.api.address, job).await
    }

    /// The index of the worker holding job `id` once it is `episodes` episodes in, and the
    /// epoch it holds it under.
    async fn holder_once_in(&self, id: &str, episodes: i64) -> (usize, i64) {
        wait_until(
            "the job a few episodes in",
            Duration::from_secs(120),
            || async {
                let row = self.store.job(id).await.ok()??;
                let pid = owner_pid(row.lease_owner.as_deref()?);
                let index = self.workers.iter().position(|w| w.pid() == pid)?;
                (row.episodes_done >= episodes).then_some((index, row.lease_epoch))
            },
        )
        .await
    }

    /// The episodes job `id` has stored so far.
    async fn episodes_done(&self, id: &str) -> i64 {
        self.store.job(id).await.unwrap().unwrap().episodes_done
    }

    /// Every job succeeded, each episode once, rows as the run with no fault.
    async fn assert_exact(&self, jobs: &[(String, Value)]) {
        for (id, spec) in jobs {
            let episodes = spec["episodes"].as_u64().unwrap();
            let row = self.store.job(id).await.unwrap().unwrap();
            assert_eq!(row.status, JobStatus::Succeeded, "{row:?}");
            assert_each_episode_once(&self.store, id, episodes).await;
            let reference = reference_rows(spec).await;
            assert_rows_equal(&self.client, &self.api.address, id, &reference).await;
        }
    }

    /// Every stored row of job `id` (episodes, checkpoints, evaluations) was written inside
    /// the claim of the epoch it records: nothing was written under a lease after it ended.
    async fn assert_written_inside_claims(&self, id: &str) {
        let claims = self.store.claims(id).await.unwrap();
        let window: HashMap<i64, (String, String)> = claims
            .iter()
            .map(|c| {
                let ended = c.ended_at.clone().expect("every claim ended");
                (c.epoch, (c.claimed_at.clone(), ended))
            })
            .collect();
        let columns = Backend::Postgres.columns("episode, lease_epoch, updated_at");
        let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
            "SELECT {columns} FROM episodes WHERE job_id = $1 \
             UNION ALL SELECT {columns} FROM checkpoints WHERE job_id = $1 \
             UNION ALL SELECT {columns} FROM evaluations WHERE job_id = $1"
        )))
        .bind(id)
        .fetch_all(&self.pool)
        .await
        .unwrap();
        for row in rows {
            let (episode, epoch, written): (i64, i64, String) =
                (row.get(0), row.get(1), row.get(2));
            let (from, until) = &window[&epoch];
            assert!(
                from <= &written && &written <= until,
                "job {id}: row of episode {episode} written at {written} under epoch {epoch}, \
                 held {from}..{until}"
            );
        }
    }

    /// How many times the workers logged `line`.
    fn logged(&self, line: &str) -> usize {
        self.workers
            .iter()
            .map(|w| w.log().matches(line).count())
            .sum()
    }
}

/// An evaluation of training job `of`'s latest checkpoint: two short episodes.
fn evaluation(of: &str) -> Value {
    json!({"kind": "eval", "episodes": 2, "hyperparameters": {"max_episode_steps": 60},
           "checkpoint": {"job_id": of, "which": "latest"}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn latency_and_loss_between_workers_and_services_lose_nothing() {
    let _one = ONE_AT_A_TIME.lock().await;
    let test = "latency_and_loss_between_workers_and_services_lose_nothing";
    let impairment = Impairment {
        delay: Duration::from_millis(100),
        loss: 0.05,
        ..Impairment::default()
    };
    // A lease many round trips long: a heartbeat that loses packets is late, not lost.
    let settings = Settings {
        lease_secs: 10,
        tick_ms: 200,
    };
    let started = Instant::now();
    let Some(lab) = Lab::start(test, 2, &settings, impairment).await else {
        return;
    };
    let specs = [tiny_training(10, 3, 100), tiny_training(11, 3, 100)];
    let mut jobs = Vec::new();
    for spec in &specs {
        jobs.push((lab.submit(spec).await, spec.clone()));
    }
    let ids: Vec<String> = jobs.iter().map(|(id, _)| id.clone()).collect();
    // One holder dies an episode in, so that a run resumes across the bad network too: the
    // other worker fetches the job's checkpoint and replay log through its own lossy link.
    let (victim, _) = lab.holder_once_in(&ids[0], 1).await;
    lab.workers[victim].signal(libc::SIGKILL);
    let took = wait_all_succeeded(&lab.store, &ids, Duration::from_secs(480)).await;
    lab.assert_exact(&jobs).await;
    for (id, _) in &jobs {
        lab.assert_written_inside_claims(id).await;
    }
    let claims = lab.store.claims(&ids[0]).await.unwrap();
    assert_eq!(claims.len(), 2, "{claims:?}");
    assert_eq!(claims[0].outcome.as_deref(), Some("expired"), "{claims:?}");
    let attempts: Vec<i64> = {
        let mut all = Vec::new();
        for id in &ids {
            all.push(lab.store.job(id).await.unwrap().unwrap().attempts);
        }
        all
    };
    for (index, link) in lab.links.iter().enumerate() {
        let (passed, dropped) = link.counts();
        eprintln!(
            "{test}: worker {index}'s link carried {passed} packets and dropped {dropped} ({:.1} %)",
            100.0 * dropped as f64 / (passed + dropped).max(1) as f64
        );
    }
    eprintln!(
        "{test}: 2 jobs × 3 episodes, one resumed after its worker was killed, succeeded in \
         {:.1} s under 200 ms round trips and 5 % loss (attempts {attempts:?}); {:.1} s in all",
        took.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_partitioned_from_the_database_is_fenced_and_its_job_moves() {
    let _one = ONE_AT_A_TIME.lock().await;
    let test = "a_worker_partitioned_from_the_database_is_fenced_and_its_job_moves";
    let settings = Settings {
        lease_secs: 3,
        tick_ms: 200,
    };
    let started = Instant::now();
    let Some(lab) = Lab::start(test, 2, &settings, Impairment::default()).await else {
        return;
    };
    let spec = tiny_training(12, 40, 150);
    let id = lab.submit(&spec).await;
    let (holder, epoch) = lab.holder_once_in(&id, 3).await;
    let database_port = lab.services.relays().database.address().port();
    lab.links[holder].set(Impairment {
        blocked_ports: BTreeSet::from([database_port]),
        ..Impairment::default()
    });
    let cut = Instant::now();
    let frozen_at = lab.episodes_done(&id).await;
    wait_until("the job to move", Duration::from_secs(30), || async {
        let row = lab.store.job(&id).await.ok()??;
        let owner = owner_pid(row.lease_owner.as_deref()?);
        (row.lease_epoch > epoch && owner != lab.workers[holder].pid()).then_some(())
    })
    .await;
    let moved_after = cut.elapsed();
    tokio::time::sleep(Duration::from_secs(30).saturating_sub(cut.elapsed())).await;
    lab.links[holder].set(Impairment::default());
    let healed = Instant::now();
    let took = wait_all_succeeded(
        &lab.store,
        std::slice::from_ref(&id),
        Duration::from_secs(180),
    )
    .await;
    // The old holder learns it lost the lease once it reaches the database again.
    let old = &lab.workers[holder];
    wait_until(
        "the old holder to find its lease lost",
        Duration::from_secs(180),
        || async { old.log().contains("lease lost").then_some(()) },
    )
    .await;
    let noticed = healed.elapsed();
    lab.assert_exact(&[(id.clone(), spec)]).await;
    lab.assert_written_inside_claims(&id).await;
    let claims = lab.store.claims(&id).await.unwrap();
    assert_eq!(claims.len(), 2, "{claims:?}");
    assert_eq!(owner_pid(&claims[0].owner), old.pid());
    assert_eq!(claims[0].outcome.as_deref(), Some("expired"), "{claims:?}");
    assert_eq!(
        claims[1].outcome.as_deref(),
        Some("succeeded"),
        "{claims:?}"
    );
    assert!(claims[0].ended_at.as_deref().unwrap() <= claims[1].claimed_at.as_str());
    eprintln!(
        "{test}: partitioned at episode {frozen_at}; the job moved {:.1} s after the cut (lease \
         {} s) and succeeded {:.1} s after the heal; the old holder found its lease lost {:.1} s \
         after the heal and wrote nothing; {:.1} s in all",
        moved_after.as_secs_f64(),
        settings.lease_secs,
        took.as_secs_f64(),
        noticed.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_restart_mid_run_loses_nothing() {
    let _one = ONE_AT_A_TIME.lock().await;
    let test = "a_database_restart_mid_run_loses_nothing";
    let settings = Settings {
        lease_secs: 10,
        tick_ms: 200,
    };
    let started = Instant::now();
    let Some(lab) = Lab::start(test, 2, &settings, Impairment::default()).await else {
        return;
    };
    let specs = [tiny_training(13, 30, 150), tiny_training(14, 30, 150)];
    let mut jobs = Vec::new();
    for spec in &specs {
        jobs.push((lab.submit(spec).await, spec.clone()));
    }
    for (id, _) in &jobs {
        lab.holder_once_in(id, 3).await;
    }
    let before: Vec<i64> = {
        let mut all = Vec::new();
        for (id, _) in &jobs {
            all.push(lab.episodes_done(id).await);
        }
        all
    };
    let down = Instant::now();
    lab.services.database.stop().unwrap();
    lab.services.database.start_again().unwrap();
    let downtime = down.elapsed();
    // Recovered once each job has stored an episode past where it was. (The test's own pool
    // finds its connections cut, and opens new ones.)
    wait_until("both jobs to move on", Duration::from_secs(60), || async {
        for ((id, _), was) in jobs.iter().zip(&before) {
            if lab.store.job(id).await.ok()??.episodes_done <= *was {
                return None;
            }
        }
        Some(())
    })
    .await;
    let recovered = down.elapsed();
    let ids: Vec<String> = jobs.iter().map(|(id, _)| id.clone()).collect();
    wait_all_succeeded(&lab.store, &ids, Duration::from_secs(180)).await;
    lab.assert_exact(&jobs).await;
    let mut attempts = Vec::new();
    for id in &ids {
        attempts.push(lab.store.job(id).await.unwrap().unwrap().attempts);
    }
    eprintln!(
        "{test}: the server was down {:.1} s (stop, start); both jobs stored new episodes {:.1} s \
         after the stop; attempts {attempts:?}; {} database-unreachable retries logged; {:.1} s \
         in all",
        downtime.as_secs_f64(),
        recovered.as_secs_f64(),
        lab.logged("database out of reach"),
        started.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_s3_outage_of_30_s_fails_no_job() {
    let _one = ONE_AT_A_TIME.lock().await;
    let test = "an_s3_outage_of_30_s_fails_no_job";
    let settings = Settings {
        lease_secs: 5,
        tick_ms: 200,
    };
    let started = Instant::now();
    let Some(lab) = Lab::start(test, 2, &settings, Impairment::default()).await else {
        return;
    };
    let first = tiny_training(15, 3, 100);
    let first_id = lab.submit(&first).await;
    wait_all_succeeded(
        &lab.store,
        std::slice::from_ref(&first_id),
        Duration::from_secs(60),
    )
    .await;
    let spec = tiny_training(16, 30, 150);
    let id = lab.submit(&spec).await;
    lab.holder_once_in(&id, 3).await;

    let s3 = &lab.services.relays().s3;
    s3.stop();
    let down = Instant::now();
    let stalled_at = lab.episodes_done(&id).await;
    // An evaluation claimed during the outage must fetch its checkpoint: its download waits.
    // (The API reaches S3 directly, so the submission's copy is made.)
    let evaluated = lab.submit(&evaluation(&first_id)).await;
    wait_until(
        "the evaluation to be claimed",
        Duration::from_secs(20),
        || async {
            let row = lab.store.job(&evaluated).await.ok()??;
            (row.status == JobStatus::Running).then_some(())
        },
    )
    .await;
    tokio::time::sleep(Duration::from_secs(30).saturating_sub(down.elapsed())).await;
    let during = lab.episodes_done(&id).await;
    s3.start_again().unwrap();
    let up = Instant::now();
    wait_until(
        "the training to move on",
        Duration::from_secs(60),
        || async {
            let row = lab.store.job(&id).await.ok()??;
            assert_ne!(row.status, JobStatus::Failed, "{row:?}");
            (row.episodes_done > during).then_some(())
        },
    )
    .await;
    let recovered = up.elapsed();
    wait_all_succeeded(
        &lab.store,
        &[id.clone(), evaluated.clone()],
        Duration::from_secs(180),
    )
    .await;
    // The same evaluation again, with S3 up all along: the same rows.
    let again = lab.submit(&evaluation(&first_id)).await;
    wait_all_succeeded(
        &lab.store,
        std::slice::from_ref(&again),
        Duration::from_secs(60),
    )
    .await;
    lab.assert_exact(&[(id.clone(), spec)]).await;
    let rows = |job: String| {
        let (client, api) = (lab.client.clone(), lab.api.address.clone());
        async move { fleet::served_rows(&client, &api, &job).await }
    };
    assert_eq!(rows(evaluated.clone()).await, rows(again).await);
    let retries = lab.logged("artifact store out of reach; retrying");
    assert!(retries > 0, "no retry was logged");
    eprintln!(
        "{test}: training stalled at episode {stalled_at} (reached {during} during the outage); \
         moved on {:.1} s after S3 came back; the evaluation claimed during the outage \
         succeeded; {retries} retries logged; {:.1} s in all",
        recovered.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}
