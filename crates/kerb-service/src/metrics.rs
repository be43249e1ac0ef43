//! The service's Prometheus metrics, kept and encoded by `prometheus-client`: HTTP request
//! counts and latency histograms recorded as requests finish, and the store's totals (jobs by
//! status, stored episodes, env frames) read at each scrape.

use super::jobs::JobStatus;
use super::store::Totals;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use std::time::Duration;
use strum::VariantArray;

/// The content type of [`ServiceMetrics::render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Upper bounds of the latency buckets, in seconds.
const BUCKETS: [f64; 10] = [0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0];

/// Labels of one request count. `route` is the matched route template, so ids do not explode
/// the label set.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    method: String,
    route: String,
    status: u16,
}

/// Labels of one latency histogram.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    method: String,
    route: String,
}

/// Labels of one job count.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabels {
    status: String,
}

type LatencyFamily = Family<RouteLabels, Histogram, fn() -> Histogram>;

/// Every metric the service exposes, registered once.
#[derive(Debug)]
pub struct ServiceMetrics {
    registry: Registry,
    requests: Family<RequestLabels, Counter>,
    latency: LatencyFamily,
    jobs: Family<StatusLabels, Gauge>,
    episodes: Gauge,
    env_steps: Gauge,
}

impl Default for ServiceMetrics {
    fn default() -> Self {
        let requests = Family::<RequestLabels, Counter>::default();
        let latency: LatencyFamily = Family::new_with_constructor(|| Histogram::new(BUCKETS));
        let jobs = Family::<StatusLabels, Gauge>::default();
        let (episodes, env_steps) = (Gauge::default(), Gauge::default());
        let mut registry = Registry::default();
        registry.register("kerb_jobs", "Jobs by status", jobs.clone());
        registry.register("kerb_episodes", "Stored episodes", episodes.clone());
        registry.register(
            "kerb_env_steps",
            "Env frames over all jobs",
            env_steps.clone(),
        );
        registry.register("kerb_http_requests", "HTTP requests", requests.clone());
        registry.register(
            "kerb_http_request_duration_seconds",
            "HTTP request latency",
            latency.clone(),
        );
        ServiceMetrics {
            registry,
            requests,
            latency,
            jobs,
            episodes,
            env_steps,
        }
    }
}

impl ServiceMetrics {
    /// Records one finished request.
    pub fn record(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        let route_labels = RouteLabels {
            method: method.to_string(),
            route: route.to_string(),
        };
        self.requests
            .get_or_create(&RequestLabels {
                method: route_labels.method.clone(),
                route: route_labels.route.clone(),
                status,
            })
            .inc();
        self.latency
            .get_or_create(&route_labels)
            .observe(elapsed.as_secs_f64());
    }

    /// The exposition text (OpenMetrics), with the store's `totals` as of this scrape; every
    /// job status is listed, 0 where no job has it.
    pub fn render(&self, totals: &Totals) -> Result<String, std::fmt::Error> {
        for &status in JobStatus::VARIANTS {
            let n = totals
                .jobs_by_status
                .iter()
                .find(|(s, _)| *s == status)
                .map_or(0, |(_, n)| *n);
            self.jobs
                .get_or_create(&StatusLabels {
                    status: status.to_string(),
                })
                .set(n);
        }
        self.episodes.set(totals.episodes);
        self.env_steps.set(totals.env_steps);
        let mut out = String::new();
        encode(&mut out, &self.registry)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_and_cumulative_buckets() {
        let m = ServiceMetrics::default();
        m.record("GET", "/v1/jobs", 200, Duration::from_millis(3));
        m.record("GET", "/v1/jobs", 200, Duration::from_millis(30));
        let text = m
            .render(&Totals {
                jobs_by_status: vec![(JobStatus::Queued, 2)],
                episodes: 5,
                env_steps: 50,
            })
            .unwrap();
        assert!(text.contains("kerb_jobs{status=\"queued\"} 2"), "{text}");
        assert!(text.contains("kerb_jobs{status=\"running\"} 0"));
        assert!(text.contains("route=\"/v1/jobs\",status=\"200\"} 2"));
        let bucket = |le: &str, n: u64| {
            format!("_bucket{{le=\"{le}\",method=\"GET\",route=\"/v1/jobs\"}} {n}\n")
        };
        assert!(text.contains(&bucket("0.005", 1)), "{text}");
        assert!(text.contains(&bucket("0.05", 2)));
        assert!(text.contains("kerb_episodes 5"));
        assert!(text.ends_with("# EOF\n"), "OpenMetrics ends with EOF");
    }
}
