//! The service's integration tests: a real server on a loopback port with a real SQLite file
//! per test. `TEST_LOG=1` shows the server's logs.

mod connections;
mod crash;
mod errors;
mod experiments;
mod fencing;
// Shared with the fleet tests; this suite uses its tiny training job.
#[allow(dead_code)]
#[path = "../common/fleet_http.rs"]
mod fleet_http;
mod helpers;
mod openapi;
mod resume;
mod scheduling;
mod training;
