//! Learning and the loops that use it: preprocessing, the paper's Q-network on candle, replay,
//! the Double DQN update, Adam with saveable state and checkpoints, then in [`run`] the episode
//! rules, presets, and the training and evaluation runners that the CLI and the service share.
//! Nothing here knows HTTP, SQL or async; only `kerb-env` lies below.

pub mod checkpoint;
pub mod config;
pub mod ddqn;
pub mod network;
pub mod optim;
pub mod preprocess;
pub mod process;
pub mod replay;
pub mod run;

pub use config::AgentConfig;
pub use ddqn::{AgentError, DdqnAgent, Decision};
