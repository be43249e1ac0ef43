//! Learning and the loops that use it: preprocessing, the paper's Q-network on candle, replay,
//! the Double DQN update, Adam with saveable state and checkpoints, then in [`run`] the episode
//! rules, presets, and the training and evaluation runners that the CLI and the service share.
//! Nothing here knows HTTP, SQL or async; only `kerb-env` lies below.

pub mod augment;
pub mod checkpoint;
pub mod config;
pub mod ddqn;
pub mod experiment;
pub mod network;
pub mod optim;
pub mod preprocess;
pub mod process;
pub mod replay;
pub mod run;
pub mod sharded;
pub mod threads;

pub use config::AgentConfig;

/// A JSON Schema string enum of a strum-named enum's names (`VariantNames`), for enums that
/// serde reads through `FromStr`, so schemars cannot see their variants.
macro_rules! schema_from_names {
    ($($name:ty),* $(,)?) => {$(
        impl schemars::JsonSchema for $name {
            fn schema_name() -> std::borrow::Cow<'static, str> {
                stringify!($name).into()
            }

            fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
                schemars::json_schema!({
                    "type": "string",
                    "enum": <$name as strum::VariantNames>::VARIANTS,
                })
            }
        }
    )*};
}

schema_from_names!(run::EpisodeRules, config::PreprocessMode, run::Preset,);
pub use ddqn::{AgentError, DdqnAgent, Decision};
