//! Learning: preprocessing, the paper's Q-network on candle, replay, the Double DQN update,
//! Adam with saveable state, and checkpoints. No HTTP, SQL or async here.

pub mod checkpoint;
pub mod config;
pub mod ddqn;
pub mod network;
pub mod optim;
pub mod preprocess;
pub mod replay;

pub use config::AgentConfig;
pub use ddqn::{AgentError, DdqnAgent, Decision};
