//! HTTP request counters and latency histograms, rendered with the store's totals as
//! Prometheus text.

use super::store::Totals;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds of the latency buckets, in seconds.
const BUCKETS: [f64; 10] = [0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0];

#[derive(Default)]
struct Latency {
    counts: [u64; BUCKETS.len()],
    sum: f64,
    total: u64,
}

/// Request counts by (method, route, status) and latencies by (method, route).
#[derive(Default)]
pub struct HttpMetrics {
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    latency: Mutex<BTreeMap<(String, String), Latency>>,
}

impl HttpMetrics {
    /// Records one finished request. `route` is the matched route template, so ids do not
    /// explode the label set.
    pub fn record(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        if let Ok(mut requests) = self.requests.lock() {
            *requests
                .entry((method.to_string(), route.to_string(), status))
                .or_default() += 1;
        }
        if let Ok(mut latency) = self.latency.lock() {
            let entry = latency
                .entry((method.to_string(), route.to_string()))
                .or_default();
            let secs = elapsed.as_secs_f64();
            for (count, bound) in entry.counts.iter_mut().zip(BUCKETS) {
                if secs <= bound {
                    *count += 1;
                }
            }
            entry.sum += secs;
            entry.total += 1;
        }
    }

    /// The Prometheus exposition text.
    pub fn render(&self, totals: &Totals) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# HELP kerb_jobs Jobs by status.\n# TYPE kerb_jobs gauge"
        );
        for &status in <super::jobs::JobStatus as strum::VariantArray>::VARIANTS {
            let n = totals
                .jobs_by_status
                .iter()
                .find(|(s, _)| s == status.as_str())
                .map_or(0, |(_, n)| *n);
            let _ = writeln!(out, "kerb_jobs{{status=\"{}\"}} {n}", status.as_str());
        }
        let _ = writeln!(
            out,
            "# HELP kerb_episodes Stored episodes.\n# TYPE kerb_episodes gauge\nkerb_episodes {}",
            totals.episodes
        );
        let _ = writeln!(
            out,
            "# HELP kerb_env_steps Env frames over all jobs.\n# TYPE kerb_env_steps gauge\nkerb_env_steps {}",
            totals.env_steps
        );
        self.render_requests(&mut out);
        self.render_latency(&mut out);
        out
    }

    fn render_requests(&self, out: &mut String) {
        let _ = writeln!(
            out,
            "# HELP kerb_http_requests_total HTTP requests.\n# TYPE kerb_http_requests_total counter"
        );
        if let Ok(requests) = self.requests.lock() {
            for ((method, route, status), n) in requests.iter() {
                let _ = writeln!(
                    out,
                    "kerb_http_requests_total{{method=\"{method}\",route=\"{}\",status=\"{status}\"}} {n}",
                    escape(route)
                );
            }
        }
    }

    fn render_latency(&self, out: &mut String) {
        let _ = writeln!(
            out,
            "# HELP kerb_http_request_duration_seconds HTTP request latency.\n# TYPE kerb_http_request_duration_seconds histogram"
        );
        let Ok(latency) = self.latency.lock() else {
            return;
        };
        for ((method, route), l) in latency.iter() {
            let labels = format!("method=\"{method}\",route=\"{}\"", escape(route));
            for (count, bound) in l.counts.iter().zip(BUCKETS) {
                let _ = writeln!(
                    out,
                    "kerb_http_request_duration_seconds_bucket{{{labels},le=\"{bound}\"}} {count}"
                );
            }
            let _ = writeln!(
                out,
                "kerb_http_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {}\n\
                 kerb_http_request_duration_seconds_sum{{{labels}}} {}\n\
                 kerb_http_request_duration_seconds_count{{{labels}}} {}",
                l.total, l.sum, l.total
            );
        }
    }
}

fn escape(label: &str) -> String {
    label.replace('\\', "\\\\").replace('"', "\\\"")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_and_cumulative_buckets() {
        let m = HttpMetrics::default();
        m.record("GET", "/v1/jobs", 200, Duration::from_millis(3));
        m.record("GET", "/v1/jobs", 200, Duration::from_millis(30));
        let text = m.render(&Totals {
            jobs_by_status: vec![("queued".into(), 2)],
            episodes: 5,
            env_steps: 50,
        });
        assert!(text.contains("kerb_jobs{status=\"queued\"} 2"));
        assert!(text.contains("kerb_jobs{status=\"running\"} 0"));
        assert!(text.contains("route=\"/v1/jobs\",status=\"200\"} 2"));
        assert!(text.contains("le=\"0.005\"} 1"));
        assert!(text.contains("le=\"0.05\"} 2"));
        assert!(text.contains("kerb_episodes 5"));
    }
}
