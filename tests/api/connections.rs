//! Slow and idle clients cannot hold the server: a connection that sends nothing, or half a
//! header, is closed after the header timeout, and meanwhile everyone else is answered.

use crate::helpers::{Options, spawn_app_with};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const IDLE: usize = 500;

#[tokio::test]
async fn idle_and_half_sent_connections_are_closed_and_do_not_block_others() {
    let app = spawn_app_with(Options {
        header_timeout_secs: 1,
        ..Options::default()
    })
    .await;
    let address = app.address.trim_start_matches("http://").to_string();
    let mut idle = Vec::with_capacity(IDLE);
    for i in 0..IDLE {
        let mut stream = TcpStream::connect(&address).await.expect("connect");
        if i % 2 == 1 {
            // Half a request head, never finished.
            stream
                .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                .await
                .unwrap();
        }
        idle.push(stream);
    }
    let started = Instant::now();
    let health = reqwest::get(app.url("/healthz")).await.expect("healthz");
    let latency = started.elapsed();
    assert_eq!(health.status(), 200);
    println!("/healthz with {IDLE} idle connections open: {latency:?}");
    // Generous against a loaded CI machine; the figure printed above is the measurement.
    assert!(latency < Duration::from_secs(1), "{latency:?}");

    // Every idle connection is closed by the server: a read sees the end of the stream
    // (or a reset), well before the test's own deadline.
    let deadline = Instant::now() + Duration::from_secs(15);
    for stream in &mut idle {
        let left = deadline.saturating_duration_since(Instant::now());
        let mut buf = [0u8; 256];
        let read = tokio::time::timeout(left, stream.read(&mut buf)).await;
        match read {
            Ok(Ok(0)) | Ok(Err(_)) => {}
            Ok(Ok(n)) => {
                // A half-sent head may get a 408 before the close; then the end follows.
                let rest = tokio::time::timeout(left, stream.read(&mut buf)).await;
                assert!(
                    matches!(rest, Ok(Ok(0)) | Ok(Err(_))),
                    "{n} bytes, then no close"
                );
            }
            Err(_) => panic!("an idle connection was still open after the header timeout"),
        }
    }
    assert_eq!(
        reqwest::get(app.url("/healthz")).await.unwrap().status(),
        200
    );
    app.stop().await;
}
