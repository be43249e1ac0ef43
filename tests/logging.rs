//! Logs as a collector reads them: `kerb serve` with its stderr piped (not a terminal) writes
//! no ANSI escape codes, and with `KERB_LOG_FORMAT=json` one JSON object a line; an unknown
//! format stops the start with the cause. (`tests/container.rs` checks the same in podman's
//! logs.)

use serde_json::Value;
use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Starts `kerb serve` on a free port with `KERB_LOG_FORMAT=format`, waits for it to listen,
/// stops it with SIGTERM; its stderr.
fn serve_and_stop(format: &str) -> String {
    let data = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["serve", "--bind", "127.0.0.1:0"])
        .arg("--data-dir")
        .arg(data.path())
        .env("KERB_LOG_FORMAT", format)
        .env_remove("RUST_LOG")
        .env_remove("NO_COLOR")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    kerb_service::testing::listening_address(&mut child);
    // SAFETY: kill(2) on our own child, which keeps its pid until we wait for it.
    assert_eq!(
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) },
        0
    );
    let started = Instant::now();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}: {stderr}");
    assert!(started.elapsed() < Duration::from_secs(10));
    stderr
}

#[test]
fn text_logs_to_a_pipe_have_no_ansi_codes() {
    let stderr = serve_and_stop("text");
    assert!(stderr.contains("kerb listening"), "{stderr}");
    assert!(stderr.contains("SIGTERM: shutting down"), "{stderr}");
    assert!(!stderr.contains('\u{1b}'), "ANSI codes: {stderr:?}");
}

#[test]
fn json_logs_are_one_object_a_line() {
    let stderr = serve_and_stop("json");
    let events: Vec<Value> = stderr
        .lines()
        .map(|line| {
            serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: not JSON: {line:?}"))
        })
        .collect();
    let listening = events
        .iter()
        .find(|e| e["message"] == "kerb listening")
        .unwrap_or_else(|| panic!("no listening event: {stderr}"));
    assert_eq!(listening["level"], "INFO");
    assert_eq!(listening["target"], "kerb_service::app");
    assert!(
        listening["address"]
            .as_str()
            .unwrap()
            .starts_with("127.0.0.1:")
    );
    assert!(listening["timestamp"].as_str().unwrap().ends_with('Z'));
    assert!(
        events
            .iter()
            .any(|e| e["message"] == "kerb service stopped")
    );
}

#[test]
fn an_unknown_log_format_stops_the_start() {
    let output = Command::new(env!("CARGO_BIN_EXE_kerb"))
        .args(["serve", "--bind", "127.0.0.1:0"])
        .env("KERB_LOG_FORMAT", "logfmt")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains(r#"KERB_LOG_FORMAT="logfmt""#), "{stderr}");
}
