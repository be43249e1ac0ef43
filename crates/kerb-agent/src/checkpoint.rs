//! Checkpoints: one safetensors file with the online and target weights and Adam's moments,
//! and in its metadata the agent config, counters, ε, Adam's step, the RNG state and the
//! caller's own keys, so a run resumes exactly where it stopped. The layout is documented in
//! `docs/CHECKPOINTS.md`.
//!
//! Files are written atomically: a temporary file in the same directory, fsync, rename, then an
//! fsync of the directory, so a reader never sees half a checkpoint.

use super::config::AgentConfig;
use super::ddqn::{AgentError, AgentProgress, DdqnAgent, fresh_adam, geometry_of};
use super::network::{PARAM_NAMES, QNetwork};
use kerb_env::{Pcg64, Pcg64State};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::{SafeTensorError, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The value of [`FORMAT_KEY`] this version writes and reads.
pub const FORMAT: &str = "kerb-ddqn-1";
/// Metadata keys with this prefix are the agent's own; callers' keys may not use it.
pub const RESERVED_PREFIX: &str = "kerb.";
/// Metadata key naming the file format.
pub const FORMAT_KEY: &str = "kerb.format";
const CONFIG_KEY: &str = "kerb.agent_config";
const DECISIONS_KEY: &str = "kerb.decisions";
const GRADIENT_STEPS_KEY: &str = "kerb.gradient_steps";
const EPSILON_KEY: &str = "kerb.epsilon";
const ADAM_STEP_KEY: &str = "kerb.adam_step";
const RNG_KEY: &str = "kerb.rng";
const SHAPE_KEY: &str = "kerb.input_shape";

/// Tensor-name prefixes of the four parameter sets.
const ONLINE: &str = "online.";
const TARGET: &str = "target.";
const ADAM_M: &str = "adam.m.";
const ADAM_V: &str = "adam.v.";

/// Why a checkpoint could not be written or read.
#[derive(Debug, Error)]
pub enum CheckpointError {
    /// A file operation failed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The safetensors container is malformed.
    #[error("not a readable safetensors file: {0}")]
    SafeTensors(#[from] SafeTensorError),
    /// The file is readable but is not a kerb checkpoint of this version.
    #[error("invalid checkpoint: {0}")]
    Invalid(String),
    /// A caller's metadata key uses the reserved prefix.
    #[error("metadata key `{0}` uses the reserved prefix `kerb.`")]
    ReservedKey(String),
}

fn invalid(message: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid(message.into())
}

pub(crate) fn io(
    action: &'static str,
    path: &Path,
) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_path_buf();
    move |source| CheckpointError::Io {
        action,
        path,
        source,
    }
}

/// Writes `agent` and `extra` to `path` atomically.
pub fn save(
    agent: &DdqnAgent,
    path: &Path,
    extra: &BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    if let Some(key) = extra.keys().find(|k| k.starts_with(RESERVED_PREFIX)) {
        return Err(CheckpointError::ReservedKey(key.clone()));
    }
    let bytes = serialize(agent, extra)?;
    write_atomically(path, &bytes)
}

fn serialize(
    agent: &DdqnAgent,
    extra: &BTreeMap<String, String>,
) -> Result<Vec<u8>, CheckpointError> {
    let shapes = agent.online().geometry().param_shapes();
    let sets = [
        (ONLINE, agent.online().values()),
        (TARGET, agent.target().values()),
        (ADAM_M, agent.adam().first_moments()),
        (ADAM_V, agent.adam().second_moments()),
    ];
    let mut owned = Vec::new();
    for (prefix, values) in sets {
        for ((name, shape), v) in PARAM_NAMES.iter().zip(&shapes).zip(values) {
            let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            owned.push((format!("{prefix}{name}"), shape.clone(), bytes));
        }
    }
    let views = owned
        .iter()
        .map(|(name, shape, bytes)| {
            Ok((
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), bytes)?,
            ))
        })
        .collect::<Result<Vec<_>, SafeTensorError>>()?;
    let metadata = metadata(agent, extra)?;
    Ok(safetensors::serialize(views, Some(metadata))?)
}

fn metadata(
    agent: &DdqnAgent,
    extra: &BTreeMap<String, String>,
) -> Result<HashMap<String, String>, CheckpointError> {
    let progress = agent.progress();
    let g = agent.online().geometry();
    let json = |e: serde_json::Error| invalid(format!("cannot encode metadata: {e}"));
    let mut m: HashMap<String, String> = extra.clone().into_iter().collect();
    m.insert(FORMAT_KEY.into(), FORMAT.into());
    m.insert(
        CONFIG_KEY.into(),
        serde_json::to_string(agent.config()).map_err(json)?,
    );
    m.insert(
        SHAPE_KEY.into(),
        format!("{},{},{}", g.channels, g.height, g.width),
    );
    m.insert(DECISIONS_KEY.into(), progress.decisions.to_string());
    m.insert(
        GRADIENT_STEPS_KEY.into(),
        progress.gradient_steps.to_string(),
    );
    // Rust prints the shortest string that parses back to the same f64.
    m.insert(EPSILON_KEY.into(), progress.epsilon.to_string());
    m.insert(ADAM_STEP_KEY.into(), agent.adam().step_count().to_string());
    m.insert(
        RNG_KEY.into(),
        serde_json::to_string(&agent.rng().state()).map_err(json)?,
    );
    Ok(m)
}

/// Writes `bytes` to `path` through a fsynced temporary file and a rename: a kill leaves the
/// old file or the new one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| invalid(format!("{} has no file name", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp).map_err(io("create", &tmp))?;
        file.write_all(bytes).map_err(io("write", &tmp))?;
        file.sync_all().map_err(io("fsync", &tmp))?;
        std::fs::rename(&tmp, path).map_err(io("rename to", path))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result?;
    // Makes the rename itself durable; some platforms cannot open directories, which is fine.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a checkpoint written by [`save`]: the agent (empty replay buffer) and the caller's
/// metadata.
pub fn load(path: &Path) -> Result<(DdqnAgent, BTreeMap<String, String>), AgentError> {
    let bytes = std::fs::read(path).map_err(io("read", path))?;
    let meta = metadata_of(&bytes)?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(CheckpointError::from)?;
    let get = |key: &str| {
        meta.get(key)
            .ok_or_else(|| invalid(format!("metadata `{key}` is missing")))
    };
    if get(FORMAT_KEY)? != FORMAT {
        return Err(invalid(format!("format `{}` is not `{FORMAT}`", get(FORMAT_KEY)?)).into());
    }
    let config: AgentConfig = serde_json::from_str(get(CONFIG_KEY)?)
        .map_err(|e| invalid(format!("agent config: {e}")))?;
    let progress = AgentProgress {
        decisions: parse(get(DECISIONS_KEY)?, DECISIONS_KEY)?,
        gradient_steps: parse(get(GRADIENT_STEPS_KEY)?, GRADIENT_STEPS_KEY)?,
        epsilon: parse(get(EPSILON_KEY)?, EPSILON_KEY)?,
    };
    let adam_step: u64 = parse(get(ADAM_STEP_KEY)?, ADAM_STEP_KEY)?;
    let rng: Pcg64State =
        serde_json::from_str(get(RNG_KEY)?).map_err(|e| invalid(format!("rng state: {e}")))?;

    let geometry = geometry_of(&config)?;
    let scale = config.preprocess.input_scale();
    let read_set = |prefix: &str| read_params(&tensors, prefix, &geometry.param_shapes());
    let online = QNetwork::from_values(geometry, scale, read_set(ONLINE)?)?;
    let target = QNetwork::from_values(geometry, scale, read_set(TARGET)?)?;
    let adam = fresh_adam(&config, &online)
        .with_state(adam_step, read_set(ADAM_M)?, read_set(ADAM_V)?)
        .ok_or_else(|| invalid("Adam moments do not match the parameters"))?;
    let agent = DdqnAgent::from_parts(
        &config,
        online,
        target,
        adam,
        Pcg64::from_state(rng),
        progress,
    )?;
    let extra = meta
        .into_iter()
        .filter(|(k, _)| !k.starts_with(RESERVED_PREFIX))
        .collect();
    Ok((agent, extra))
}

/// Everything a checkpoint file holds, in a form that compares: every tensor's raw bytes and
/// every metadata entry (the agent's and the caller's), each by name. Two files with equal
/// contents are the same checkpoint even when their bytes differ (safetensors writes the
/// metadata in hash order).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CheckpointContents {
    /// Tensor name → dtype, shape and little-endian data.
    pub tensors: BTreeMap<String, (String, Vec<usize>, Vec<u8>)>,
    /// Metadata key → value.
    pub metadata: BTreeMap<String, String>,
}

/// Reads a checkpoint's metadata, the agent's keys and the caller's, without building the
/// agent.
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, CheckpointError> {
    let bytes = std::fs::read(path).map_err(io("read", path))?;
    metadata_of(&bytes)
}

fn metadata_of(bytes: &[u8]) -> Result<BTreeMap<String, String>, CheckpointError> {
    let (_, header) = SafeTensors::read_metadata(bytes)?;
    Ok(header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect())
}

/// Reads a checkpoint's [`CheckpointContents`].
pub fn contents(path: &Path) -> Result<CheckpointContents, CheckpointError> {
    let bytes = std::fs::read(path).map_err(io("read", path))?;
    let metadata = metadata_of(&bytes)?;
    let tensors = SafeTensors::deserialize(&bytes)?
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let entry = (
                format!("{:?}", view.dtype()),
                view.shape().to_vec(),
                view.data().to_vec(),
            );
            (name, entry)
        })
        .collect();
    Ok(CheckpointContents { tensors, metadata })
}

fn parse<T: std::str::FromStr>(text: &str, key: &str) -> Result<T, CheckpointError> {
    text.parse()
        .map_err(|_| invalid(format!("metadata `{key}` = `{text}` does not parse")))
}

fn read_params(
    tensors: &SafeTensors<'_>,
    prefix: &str,
    shapes: &[Vec<usize>],
) -> Result<Vec<Vec<f32>>, CheckpointError> {
    PARAM_NAMES
        .iter()
        .zip(shapes)
        .map(|(name, shape)| {
            let full = format!("{prefix}{name}");
            let view = tensors
                .tensor(&full)
                .map_err(|_| invalid(format!("tensor `{full}` is missing")))?;
            if view.dtype() != Dtype::F32 || view.shape() != shape.as_slice() {
                return Err(invalid(format!(
                    "tensor `{full}` is {:?} {:?}, expected F32 {shape:?}",
                    view.dtype(),
                    view.shape()
                )));
            }
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::Preset;

    #[test]
    fn reserved_keys_and_garbage_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let agent = DdqnAgent::new(&Preset::Seed.hyperparameters().agent, 0).unwrap();
        let mut extra = BTreeMap::new();
        extra.insert("kerb.decisions".to_string(), "1".to_string());
        let path = dir.path().join("a.safetensors");
        assert!(matches!(
            agent.save(&path, &extra),
            Err(AgentError::Checkpoint(CheckpointError::ReservedKey(_)))
        ));
        assert!(!path.exists());
        std::fs::write(&path, b"not a checkpoint").unwrap();
        assert!(DdqnAgent::load(&path).is_err());
        assert!(DdqnAgent::load(&dir.path().join("missing")).is_err());
    }

    #[test]
    fn save_leaves_no_temporary_files() {
        let dir = tempfile::tempdir().unwrap();
        let agent = DdqnAgent::new(&Preset::Paper.hyperparameters().agent, 0).unwrap();
        let path = dir.path().join("latest.safetensors");
        agent.save(&path, &BTreeMap::new()).unwrap();
        agent.save(&path, &BTreeMap::new()).unwrap();
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("latest.safetensors")]);
    }
}
