//! kerb: Double DQN agents on a fast Rust CarRacing, trained and evaluated as a service.
//!
//! The layers point one way: [`service`] → [`run`] → [`agent`] → [`env`]. Nothing below
//! `service` knows about HTTP, SQL or async; nothing in `env` knows about learning.

pub mod agent;
pub mod cli;
pub mod env;
pub mod plot;
pub mod run;
pub mod service;
mod simd;
