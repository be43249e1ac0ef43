//! A chaos soak (issue 37, item 3): an API-only `kerb serve` and 4 `kerb worker`s on a
//! private PostgreSQL and moto's S3 server, 300 jobs of mixed kinds and lengths (tiny
//! trainings of 1 to 6 episodes, evaluations of 1 or 2 episodes of their checkpoints), fed
//! through the API so that a few always wait in the queue. The first fifth runs calm; for
//! the rest, every 1 to 4 s one process (the API or a worker, drawn from a seeded generator,
//! so a failure replays with the same `KERB_CHAOS_SEED`) gets SIGKILL (and is started again at
//! once, as a supervisor would) or SIGSTOP (and SIGCONT 1 to 5 s later, past the 2 s lease
//! or not). Submissions carry submission ids and are sent again until answered, so a
//! killed or frozen API makes no job twice and loses none.
//!
//! At the end the counts are exact (every job succeeded, each episode of each job stored
//! once, one job per submission), nothing is stuck (no job running, no lease held, every
//! claim ended, no two claims of a job overlapping), and the figures are printed: the claim
//! latency (from a job becoming claimable, at its submission or when its previous lease
//! ended, to its claim) and jobs per minute, calm and under chaos, and the signals sent.
//!
//! `KERB_CHAOS_JOBS` (default 300) makes it longer by hand; the default fits CI's 10 minutes.
//! Needs PostgreSQL's programs and moto: skipped, and said so, without, unless
//! `KERB_REQUIRE_SERVICES` is set. No root needed: the processes share the test's network.

#[path = "common/csv_rows.rs"]
mod csv_rows;
// Shared with tests/faults.rs, which uses all of it.
#[allow(dead_code)]
#[path = "common/fleet.rs"]
mod fleet;
#[allow(dead_code)]
#[path = "common/fleet_http.rs"]
mod fleet_http;
#[allow(dead_code)]
#[path = "common/netlab.rs"]
mod netlab;
#[allow(dead_code)]
#[path = "common/relay.rs"]
mod relay;
#[path = "common/seeded.rs"]
mod seeded;

use fleet::{Member, Services, Settings};
use fleet_http::{assert_each_episode_once, tiny_training};
use kerb_service::jobs::JobStatus;
use kerb_service::store::Store;
use seeded::SplitMix;
use serde_json::{Value, json};
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// Jobs kept waiting in the queue while there are more to submit: enough that no worker
/// idles for want of work, few enough that a job's wait is about claiming, not queueing.
const QUEUED: i64 = 6;

/// The fleet's processes: index 0 the API, then the workers.
struct Fleet {
    members: Vec<Member>,
    services: Services,
    settings: Settings,
}

impl Fleet {
    fn api(&self) -> &str {
        &self.members[0].address
    }

    /// Starts process `index` again, as it was (the API or a worker).
    fn restart(&mut self, index: usize) {
        let member = tokio::task::block_in_place(|| {
            if index == 0 {
                Member::api(&self.services, &self.settings)
            } else {
                Member::worker(&self.services, None, &self.settings)
            }
        });
        self.members[index] = member;
    }
}

/// What the chaos did.
#[derive(Debug, Default)]
struct Signals {
    kills: HashMap<&'static str, u32>,
    stops: HashMap<&'static str, u32>,
}

/// The chaos: at each turn, one process killed (and restarted) or frozen (and thawed later).
struct Chaos {
    random: SplitMix,
    next_turn: Instant,
    /// Frozen processes, by index, with when they are to be woken.
    frozen: HashMap<usize, Instant>,
    signals: Signals,
}

impl Chaos {
    fn new(seed: u64) -> Chaos {
        Chaos {
            random: SplitMix(seed),
            next_turn: Instant::now(),
            frozen: HashMap::new(),
            signals: Signals::default(),
        }
    }

    fn seconds(&mut self, from: u64, to: u64) -> Duration {
        Duration::from_millis(1000 * from + self.random.below(1000 * (to - from) + 1))
    }

    /// Wakes whoever is due, and takes a turn when one is due.
    fn act(&mut self, fleet: &mut Fleet) {
        let now = Instant::now();
        let due: Vec<usize> = (self.frozen.iter())
            .filter(|(_, wake)| **wake <= now)
            .map(|(i, _)| *i)
            .collect();
        for index in due {
            fleet.members[index].signal(libc::SIGCONT);
            self.frozen.remove(&index);
        }
        if now < self.next_turn {
            return;
        }
        self.next_turn = now + self.seconds(1, 4);
        let index = self.random.below(fleet.members.len() as u64) as usize;
        let role = if index == 0 { "api" } else { "worker" };
        if self.random.chance() < 0.5 {
            fleet.members[index].signal(libc::SIGKILL);
            self.frozen.remove(&index);
            fleet.restart(index);
            *self.signals.kills.entry(role).or_default() += 1;
        } else if !self.frozen.contains_key(&index) {
            fleet.members[index].signal(libc::SIGSTOP);
            let wake = now + self.seconds(1, 5);
            self.frozen.insert(index, wake);
            *self.signals.stops.entry(role).or_default() += 1;
        }
    }

    /// Wakes every frozen process.
    fn end(&mut self, fleet: &Fleet) {
        for (index, _) in self.frozen.drain() {
            fleet.members[index].signal(libc::SIGCONT);
        }
    }
}

/// The jobs to submit, in order: (submission id, body). Trainings and evaluations mixed;
/// an evaluation names an earlier training of its phase (by submission id, filled in with
/// its job id once that training has succeeded).
fn plan(random: &mut SplitMix, count: usize) -> Vec<(String, Value)> {
    let calm = count / 5;
    let mut trainings: Vec<String> = Vec::new();
    (0..count)
        .map(|n| {
            let phase = if n < calm { "calm" } else { "storm" };
            let key = format!("chaos/{phase}/{n}");
            let first_of_phase = n == 0 || n == calm;
            if !first_of_phase && random.below(4) == 0 {
                let of = &trainings
                    [trainings.len() - 1 - random.below(2.min(trainings.len() as u64)) as usize];
                let episodes = 1 + random.below(2);
                let body = json!({"kind": "eval", "episodes": episodes,
                                  "hyperparameters": {"max_episode_steps": 40},
                                  "checkpoint": {"submission": of, "which": "latest"}});
                (key, body)
            } else {
                let episodes = 1 + random.below(6);
                let frames = [40, 60, 100][random.below(3) as usize];
                trainings.push(key.clone());
                (key, tiny_training(random.below(1000), episodes, frames))
            }
        })
        .collect()
}

/// Submits `body` as `key` (an evaluation once the training it names has succeeded); its
/// job id, or `None` when the API did not answer (killed, frozen) or it must wait.
async fn try_submit(
    client: &reqwest::Client,
    api: &str,
    store: &Store,
    key: &str,
    body: &Value,
    ids: &HashMap<String, String>,
) -> Option<String> {
    let mut body = body.clone();
    if let Some(of) = body["checkpoint"]["submission"].as_str() {
        let training = ids.get(of)?;
        if store.job(training).await.ok()??.status != JobStatus::Succeeded {
            return None;
        }
        body["checkpoint"] = json!({"job_id": training, "which": "latest"});
    }
    body["submission_id"] = json!(key);
    let response = client
        .post(format!("{api}/v1/jobs"))
        .json(&body)
        .send()
        .await
        .ok()?;
    if !response.status().is_success() {
        return None;
    }
    let job: Value = response.json().await.ok()?;
    job["id"].as_str().map(str::to_string)
}

/// Jobs of ours in the queue.
async fn queued(pool: &sqlx::AnyPool) -> i64 {
    sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = 'queued'")
        .fetch_one(pool)
        .await
        .unwrap_or(i64::MAX)
}

/// Claim latency (seconds from a job becoming claimable to its claim) of every claim of the
/// jobs whose submission ids start with `prefix`, and their throughput (jobs a minute, from
/// the first submission to the last finish).
async fn figures(pool: &sqlx::AnyPool, prefix: &str) -> (Vec<f64>, f64) {
    let pattern = format!("{prefix}%");
    let latencies: Vec<f64> = sqlx::query_scalar(
        "SELECT CAST(EXTRACT(EPOCH FROM c.claimed_at - COALESCE(p.ended_at, j.created_at)) \
         AS DOUBLE PRECISION) FROM claims c JOIN jobs j ON j.id = c.job_id \
         LEFT JOIN claims p ON p.job_id = c.job_id AND p.epoch = c.epoch - 1 \
         WHERE j.submission_id LIKE $1",
    )
    .bind(&pattern)
    .fetch_all(pool)
    .await
    .unwrap();
    let (count, span): (i64, f64) = sqlx::query_as(
        "SELECT COUNT(*), CAST(EXTRACT(EPOCH FROM MAX(finished_at) - MIN(created_at)) \
         AS DOUBLE PRECISION) FROM jobs WHERE submission_id LIKE $1",
    )
    .bind(&pattern)
    .fetch_one(pool)
    .await
    .unwrap();
    (latencies, count as f64 / (span / 60.0))
}

/// Seconds from a lease's end to the next claim of its job, for every job taken over.
async fn retake_latencies(pool: &sqlx::AnyPool) -> Vec<f64> {
    sqlx::query_scalar(
        "SELECT CAST(EXTRACT(EPOCH FROM c.claimed_at - p.ended_at) AS DOUBLE PRECISION) \
         FROM claims c JOIN claims p ON p.job_id = c.job_id AND p.epoch = c.epoch - 1 \
         WHERE p.outcome = 'expired'",
    )
    .fetch_all(pool)
    .await
    .unwrap()
}

/// "p50 x s, p95 y s, max z s" of `values`.
fn percentiles(values: &mut [f64]) -> String {
    if values.is_empty() {
        return "none".into();
    }
    values.sort_by(f64::total_cmp);
    let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
    format!(
        "p50 {:.2} s, p95 {:.2} s, max {:.2} s over {} claims",
        at(0.5),
        at(0.95),
        at(1.0),
        values.len()
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_under_random_kills_and_freezes_loses_nothing() {
    let test = "a_fleet_under_random_kills_and_freezes_loses_nothing";
    let count: usize = std::env::var("KERB_CHAOS_JOBS")
        .ok()
        .and_then(|n| n.parse().ok())
        .unwrap_or(300);
    let seed: u64 = std::env::var("KERB_CHAOS_SEED")
        .ok()
        .and_then(|n| n.parse().ok())
        .unwrap_or(37);
    let Some(services) = Services::start(test) else {
        return;
    };
    eprintln!("{test}: {count} jobs, seed {seed} (KERB_CHAOS_JOBS, KERB_CHAOS_SEED)");
    let started = Instant::now();
    let settings = Settings {
        lease_secs: 2,
        tick_ms: 100,
    };
    let mut members = vec![Member::api(&services, &settings)];
    members.extend((0..4).map(|_| Member::worker(&services, None, &settings)));
    let url = services.database_url(false);
    let mut fleet = Fleet {
        members,
        services,
        settings,
    };
    let store = Store::connect(&url).await.unwrap();
    let pool = sqlx::AnyPool::connect(&url).await.unwrap();
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(3))
        .build()
        .unwrap();
    let mut random = SplitMix(seed);
    let jobs = plan(&mut random, count);
    let calm = count / 5;
    let mut chaos = Chaos::new(random.next_u64());
    let mut ids: HashMap<String, String> = HashMap::new();
    let mut next = 0;
    let limit = Duration::from_secs(60 + count as u64 * 2);
    // Feed the queue, calm first; the chaos starts with the first job of the storm and lasts
    // until every job has succeeded.
    loop {
        assert!(started.elapsed() < limit, "the soak ran past {limit:?}");
        if next > calm {
            chaos.act(&mut fleet);
        }
        // The storm's first job waits for the calm ones to finish, so that the two phases'
        // figures are apart.
        let may_submit = next < jobs.len() && (next != calm || unfinished(&pool).await == 0);
        if may_submit && queued(&pool).await < QUEUED {
            let (key, body) = &jobs[next];
            if let Some(id) = try_submit(&client, fleet.api(), &store, key, body, &ids).await {
                ids.insert(key.clone(), id);
                next += 1;
                continue;
            }
        }
        if next == jobs.len() && unfinished(&pool).await == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    chaos.end(&fleet);
    eprintln!(
        "{test}: every job succeeded after {:.1} s",
        started.elapsed().as_secs_f64()
    );

    // Exact counts: one job per submission, each succeeded with each episode once.
    let all = store.all_jobs().await.unwrap();
    assert_eq!(all.len(), count, "one job per submission");
    for job in &all {
        assert_eq!(job.status, JobStatus::Succeeded, "{job:?}");
        assert_each_episode_once(&store, &job.id, job.total_episodes as u64).await;
    }
    // Nothing stuck: no lease held, every claim ended, no two claims of a job at once.
    let held: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM jobs WHERE status = 'running' OR lease_owner IS NOT NULL",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(held, 0, "a job still holds a lease");
    for job in &all {
        let claims = store.claims(&job.id).await.unwrap();
        for pair in claims.windows(2) {
            let ended = pair[0].ended_at.as_deref().expect("an earlier claim ended");
            assert!(
                ended <= pair[1].claimed_at.as_str(),
                "{}: {claims:?}",
                job.id
            );
        }
        assert!(claims.iter().all(|c| c.ended_at.is_some()), "{claims:?}");
    }
    let (mut calm_latency, calm_rate) = figures(&pool, "chaos/calm/").await;
    let (mut storm_latency, storm_rate) = figures(&pool, "chaos/storm/").await;
    let mut retaken = retake_latencies(&pool).await;
    eprintln!(
        "{test}: calm ({calm} jobs): claim latency {}; {calm_rate:.1} jobs/min",
        percentiles(&mut calm_latency)
    );
    eprintln!(
        "{test}: chaos ({} jobs): claim latency {}; {storm_rate:.1} jobs/min; of which jobs \
         taken over after their lease expired: {}",
        count - calm,
        percentiles(&mut storm_latency),
        percentiles(&mut retaken)
    );
    eprintln!(
        "{test}: signals {:?}; {:.1} s in all",
        chaos.signals,
        started.elapsed().as_secs_f64()
    );
}

/// Jobs not yet succeeded (panicking on one that failed).
async fn unfinished(pool: &sqlx::AnyPool) -> i64 {
    let (open, failed): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*) FILTER (WHERE status <> 'succeeded'), \
         COUNT(*) FILTER (WHERE status = 'failed') FROM jobs",
    )
    .fetch_one(pool)
    .await
    .unwrap_or((i64::MAX, 0));
    assert_eq!(failed, 0, "a job failed");
    open
}
