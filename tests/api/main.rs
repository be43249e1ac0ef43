//! The service's integration tests: a real server on a loopback port with a real SQLite file
//! per test. `TEST_LOG=1` shows the server's logs.

mod connections;
mod crash;
mod errors;
mod experiments;
mod fencing;
mod helpers;
mod openapi;
mod resume;
mod scheduling;
mod training;
