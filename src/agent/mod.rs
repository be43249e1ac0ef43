//! Learning: preprocessing, the paper's Q-network on candle, replay, the Double DQN update,
//! Adam with saveable state, and checkpoints. No HTTP, SQL or async here.

pub mod config;
pub mod network;
pub mod preprocess;

pub use config::AgentConfig;
