//! Artifacts: the files a job leaves (checkpoints, replay-log segments, an evaluation's
//! checkpoint and GIF), kept in an object store (the `object_store` crate) so that any
//! machine of a fleet can resume or serve them: a local directory by default, or
//! `s3://bucket/prefix` on S3 or a compatible server.
//!
//! A run still works in a local directory; at each episode boundary the scheduler uploads what
//! the boundary wrote, then records the rows that point at it, so a row never names an object
//! that is not complete. Keys carry the lease epoch of the run that wrote them
//! (`jobs/<id>/e<epoch>/…`): a run that lost its lease and goes on writing only touches its
//! own epoch's keys, which no row points at once its lease is gone, and a run that resumes a
//! job reads only the epoch that wrote the job's latest checkpoint (copying what it still
//! needs into its own epoch as it goes). Uploads and downloads stream in parts, so a file is
//! never held in memory whole.
//!
//! An S3 store may be out of reach for a while (a restart, a network fault). Each request
//! already retries a few times inside `object_store` (its [`RetryConfig`]: connection errors,
//! 5xx, timeouts of idempotent requests, each multipart part on its own, for at most 20 s);
//! past that, every operation here is tried again whole, with exponential backoff and a
//! warning per retry, until its [`Patience`] runs out. Whole, because `object_store` cannot
//! repeat what it has partly done: a multipart upload that lost a part, a download that broke
//! mid-stream. An upload reads its file again from the start and a download rewrites its
//! file, so a retried operation leaves what a first try would have.

use bytes::Bytes;
use futures::TryFutureExt;
use futures::stream::{BoxStream, StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::path::Path as Key;
use object_store::{
    ClientConfigKey, ObjectStore, ObjectStoreExt, PutPayload, RetryConfig, WriteMultipart,
};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use thiserror::Error;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Files up to this size go up in one request; larger ones in parts of this size.
const PART_BYTES: usize = 8 * 1024 * 1024;
/// Parts in flight at once per upload.
const PARTS_IN_FLIGHT: usize = 2;

/// How long artifact operations keep trying through an outage of their store before they
/// fail (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Patience {
    /// Time from an operation's first try after which no retry starts; zero retries nothing.
    pub give_up_after: Duration,
    /// The wait before the first retry; each later wait doubles it, up to `longest_wait`.
    pub first_wait: Duration,
    /// The longest wait between two tries.
    pub longest_wait: Duration,
}

impl Patience {
    /// Retries for up to `give_up_after`, waiting 0.1 s doubling to 5 s between tries (as the
    /// scheduler waits for its database).
    pub fn for_up_to(give_up_after: Duration) -> Patience {
        Patience {
            give_up_after,
            first_wait: Duration::from_millis(100),
            longest_wait: Duration::from_secs(5),
        }
    }

    /// No retry beyond `object_store`'s own: a local directory's errors are its disk's, which
    /// waiting does not mend.
    pub const NONE: Patience = Patience {
        give_up_after: Duration::ZERO,
        first_wait: Duration::ZERO,
        longest_wait: Duration::ZERO,
    };
}

impl Default for Patience {
    /// Five minutes: a store restarting, or a network fault healing, fails no job.
    fn default() -> Patience {
        Patience::for_up_to(Duration::from_secs(300))
    }
}

/// An artifact failure.
#[derive(Debug, Error)]
pub enum ArtifactError {
    /// The URL names no store kerb can use.
    #[error(
        "`{0}` is not an artifact store kerb knows: use a directory, file:///dir or s3://bucket[/prefix]"
    )]
    UnsupportedUrl(String),
    /// The store refused or failed an operation.
    #[error("artifact store {store}: {source}")]
    Store {
        /// Which store.
        store: String,
        /// Why.
        #[source]
        source: object_store::Error,
    },
    /// A local file could not be read or written.
    #[error("{path}: {source}")]
    Local {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// Where a job's artifacts live, and the store they live in; cheap to clone.
#[derive(Clone, Debug)]
pub struct Artifacts {
    store: Arc<dyn ObjectStore>,
    root: Key,
    description: String,
    patience: Patience,
}

/// An object's key and size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Stored {
    /// Key, relative to the store's root.
    pub key: String,
    /// Bytes.
    pub size: u64,
}

impl ArtifactError {
    /// Whether trying again later may succeed: the store out of reach or failing inside
    /// (`object_store` reports connection errors, timeouts and 5xx answers as `Generic`
    /// once its own retries are spent), not a refusal (missing object, denied access) nor a
    /// local file's error.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            ArtifactError::Store {
                source: object_store::Error::Generic { .. } | object_store::Error::JoinError { .. },
                ..
            }
        )
    }
}

impl Artifacts {
    /// Opens the store a URL names: a path or `file://` URL (a local directory, created if
    /// missing), or `s3://bucket[/prefix]`, whose endpoint, region and credentials come from
    /// the usual AWS variables (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
    /// `AWS_SESSION_TOKEN`, `AWS_REGION`, `AWS_ENDPOINT_URL` for an S3-compatible server,
    /// `AWS_ALLOW_HTTP=true` for a plain-HTTP one).
    pub fn open(url: &str) -> Result<Artifacts, ArtifactError> {
        if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(ArtifactError::UnsupportedUrl(url.to_string()));
            }
            let store = AmazonS3Builder::from_env()
                .with_bucket_name(bucket)
                .with_retry(RetryConfig {
                    max_retries: 3,
                    retry_timeout: Duration::from_secs(20),
                    ..RetryConfig::default()
                })
                // As config keys, not fresh client options, which would drop those read
                // from the environment (`AWS_ALLOW_HTTP` among them).
                .with_config(
                    AmazonS3ConfigKey::Client(ClientConfigKey::ConnectTimeout),
                    "5 seconds",
                )
                .with_config(
                    AmazonS3ConfigKey::Client(ClientConfigKey::Timeout),
                    "300 seconds",
                )
                .build()
                .map_err(|source| ArtifactError::Store {
                    store: url.to_string(),
                    source,
                })?;
            return Ok(Artifacts {
                store: Arc::new(store),
                root: Key::from(prefix),
                description: url.to_string(),
                patience: Patience::default(),
            });
        }
        if url.contains("://") && !url.starts_with("file://") {
            return Err(ArtifactError::UnsupportedUrl(url.to_string()));
        }
        let dir = PathBuf::from(url.trim_start_matches("file://"));
        std::fs::create_dir_all(&dir).map_err(|source| ArtifactError::Local {
            path: dir.clone(),
            source,
        })?;
        // Deleting an object also removes the directories it leaves empty, so a deleted or
        // refused job leaves no directory behind, as it leaves no key in S3.
        let store = LocalFileSystem::new_with_prefix(&dir)
            .map_err(|source| ArtifactError::Store {
                store: dir.display().to_string(),
                source,
            })?
            .with_automatic_cleanup(true);
        Ok(Artifacts {
            store: Arc::new(store),
            root: Key::default(),
            description: dir.display().to_string(),
            patience: Patience::NONE,
        })
    }

    /// The same store, riding out outages with `patience` (an S3 store's default is
    /// [`Patience::default`]; a directory's is [`Patience::NONE`], which this keeps).
    pub fn with_patience(mut self, patience: Patience) -> Artifacts {
        if self.patience != Patience::NONE {
            self.patience = patience;
        }
        self
    }

    /// Runs `operation` (named `what` on `relative` in the log) until it succeeds, fails for
    /// a reason waiting does not mend, or the store's patience is spent.
    async fn patiently<T, F, Fut>(
        &self,
        what: &str,
        relative: &str,
        mut operation: F,
    ) -> Result<T, ArtifactError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, ArtifactError>>,
    {
        let started = tokio::time::Instant::now();
        let mut wait = self.patience.first_wait;
        let mut retry = 0u32;
        loop {
            match operation().await {
                Err(e)
                    if e.is_transient()
                        && started.elapsed() + wait <= self.patience.give_up_after =>
                {
                    retry += 1;
                    tracing::warn!(
                        store = %self.description, operation = what, key = relative, retry,
                        retry_in = ?wait, error = %e, "artifact store out of reach; retrying"
                    );
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(self.patience.longest_wait);
                }
                result => return result,
            }
        }
    }

    /// Proves the store answers (and, for S3, that the bucket exists and the credentials
    /// are accepted) by writing, reading and deleting a small object: at start, a clear
    /// error rather than a job failing later.
    pub async fn check(&self) -> Result<(), ArtifactError> {
        let probe = self.key("probe");
        let body = Bytes::from_static(b"kerb");
        self.store
            .put(&probe, PutPayload::from(body.clone()))
            .await
            .map_err(|e| self.error(e))?;
        let read = self.store.get(&probe).await.map_err(|e| self.error(e))?;
        read.bytes().await.map_err(|e| self.error(e))?;
        self.store.delete(&probe).await.map_err(|e| self.error(e))
    }

    fn error(&self, source: object_store::Error) -> ArtifactError {
        ArtifactError::Store {
            store: self.description.clone(),
            source,
        }
    }

    fn key(&self, relative: &str) -> Key {
        let mut key = self.root.clone();
        for part in relative.split('/').filter(|p| !p.is_empty()) {
            key = key.clone().join(part);
        }
        key
    }

    fn relative(&self, key: &Key) -> String {
        key.prefix_match(&self.root)
            .map(|parts| {
                parts
                    .map(|p| p.as_ref().to_string())
                    .collect::<Vec<_>>()
                    .join("/")
            })
            .unwrap_or_else(|| key.to_string())
    }

    /// Uploads a local file under `relative`, streaming it in parts when it is large.
    /// The object appears whole or not at all. Retried whole, the file read again from its
    /// start, while the store is out of reach (see [`Patience`]).
    pub async fn upload(&self, local: &Path, relative: &str) -> Result<Stored, ArtifactError> {
        let key = self.key(relative);
        let size = self
            .patiently("upload", relative, || self.upload_once(local, &key))
            .await?;
        Ok(Stored {
            key: relative.to_string(),
            size,
        })
    }

    /// One try of [`Artifacts::upload`]; its size.
    async fn upload_once(&self, local: &Path, key: &Key) -> Result<u64, ArtifactError> {
        let local_error = |source| ArtifactError::Local {
            path: local.to_path_buf(),
            source,
        };
        let mut file = tokio::fs::File::open(local).await.map_err(local_error)?;
        let size = file.metadata().await.map_err(local_error)?.len();
        if size as usize <= PART_BYTES {
            let mut body = Vec::with_capacity(size as usize);
            file.read_to_end(&mut body).await.map_err(local_error)?;
            self.store
                .put(key, PutPayload::from(body))
                .await
                .map_err(|e| self.error(e))?;
            return Ok(size);
        }
        let upload = self
            .store
            .put_multipart(key)
            .await
            .map_err(|e| self.error(e))?;
        let mut parts = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
        let mut buffer = vec![0u8; PART_BYTES];
        let written: Result<(), ArtifactError> = async {
            loop {
                let read = file.read(&mut buffer).await.map_err(local_error)?;
                if read == 0 {
                    return Ok(());
                }
                parts
                    .wait_for_capacity(PARTS_IN_FLIGHT)
                    .await
                    .map_err(|e| self.error(e))?;
                parts.write(&buffer[..read]);
            }
        }
        .await;
        match written {
            Ok(()) => parts.finish().await.map_err(|e| self.error(e))?,
            Err(e) => {
                // The parts already sent are dropped by the store, not left to bill.
                if let Err(abort) = parts.abort().await {
                    tracing::warn!(key = %key, error = %abort, "aborting a failed multipart upload failed");
                }
                return Err(e);
            }
        };
        Ok(size)
    }

    /// Downloads `relative` into a local file (through a temporary file beside it, renamed
    /// into place once complete), streaming. Retried whole, the temporary file written anew,
    /// while the store is out of reach, broken streams included (see [`Patience`]).
    pub async fn download(&self, relative: &str, local: &Path) -> Result<u64, ArtifactError> {
        let local_error = |source| ArtifactError::Local {
            path: local.to_path_buf(),
            source,
        };
        if let Some(parent) = local.parent() {
            tokio::fs::create_dir_all(parent)
                .await
                .map_err(local_error)?;
        }
        let partial = local.with_extension("partial");
        let size = self
            .patiently("download", relative, || {
                self.download_once(relative, &partial)
            })
            .await?;
        tokio::fs::rename(&partial, local)
            .await
            .map_err(local_error)?;
        Ok(size)
    }

    /// One try of [`Artifacts::download`], into `partial`; the bytes written.
    async fn download_once(&self, relative: &str, partial: &Path) -> Result<u64, ArtifactError> {
        let local_error = |source| ArtifactError::Local {
            path: partial.to_path_buf(),
            source,
        };
        let mut file = tokio::fs::File::create(partial)
            .await
            .map_err(local_error)?;
        let mut body = self.read_once(relative).await?;
        let mut size = 0;
        while let Some(chunk) = body.next().await {
            let chunk = chunk?;
            size += chunk.len() as u64;
            file.write_all(&chunk).await.map_err(local_error)?;
        }
        file.sync_all().await.map_err(local_error)?;
        Ok(size)
    }

    /// An object's bytes as a stream (for an HTTP response). Opening it is retried while the
    /// store is out of reach (see [`Patience`]); a stream that breaks once open is the
    /// reader's to retry.
    pub async fn read(
        &self,
        relative: &str,
    ) -> Result<BoxStream<'static, Result<Bytes, ArtifactError>>, ArtifactError> {
        self.patiently("read", relative, || self.read_once(relative))
            .await
    }

    /// One try of [`Artifacts::read`].
    async fn read_once(
        &self,
        relative: &str,
    ) -> Result<BoxStream<'static, Result<Bytes, ArtifactError>>, ArtifactError> {
        let found = self
            .store
            .get(&self.key(relative))
            .await
            .map_err(|e| self.error(e))?;
        let description = self.description.clone();
        Ok(found
            .into_stream()
            .map_err(move |source| ArtifactError::Store {
                store: description.clone(),
                source,
            })
            .boxed())
    }

    /// Whether an object exists. (This and the operations below retry as the ones above do:
    /// a run lists, copies and deletes objects too, and an outage must fail none of them.)
    pub async fn exists(&self, relative: &str) -> Result<bool, ArtifactError> {
        let key = self.key(relative);
        self.patiently("head", relative, || async {
            match self.store.head(&key).await {
                Ok(_) => Ok(true),
                Err(object_store::Error::NotFound { .. }) => Ok(false),
                Err(e) => Err(self.error(e)),
            }
        })
        .await
    }

    /// Copies an object within the store (server-side where the store can).
    pub async fn copy(&self, from: &str, to: &str) -> Result<(), ArtifactError> {
        let (source, target) = (self.key(from), self.key(to));
        self.patiently("copy", to, || async {
            self.store
                .copy(&source, &target)
                .await
                .map_err(|e| self.error(e))
        })
        .await
    }

    /// Deletes an object; one already gone is no error.
    pub async fn delete(&self, relative: &str) -> Result<(), ArtifactError> {
        let key = self.key(relative);
        self.patiently("delete", relative, || async {
            match self.store.delete(&key).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(self.error(e)),
            }
        })
        .await
    }

    /// The objects under a prefix (a "directory" of keys), with their sizes.
    pub async fn list(&self, prefix: &str) -> Result<Vec<Stored>, ArtifactError> {
        let key = self.key(prefix);
        let found: Vec<_> = self
            .patiently("list", prefix, || {
                self.store
                    .list(Some(&key))
                    .try_collect::<Vec<_>>()
                    .map_err(|e| self.error(e))
            })
            .await?;
        Ok(found
            .into_iter()
            .map(|meta| Stored {
                key: self.relative(&meta.location),
                size: meta.size,
            })
            .collect())
    }

    /// Deletes every object under a prefix.
    pub async fn delete_prefix(&self, prefix: &str) -> Result<(), ArtifactError> {
        for object in self.list(prefix).await? {
            self.delete(&object.key).await?;
        }
        Ok(())
    }
}

/// Where a job's artifacts go: under `jobs/<id>/`.
pub fn job_prefix(job_id: &str) -> String {
    format!("jobs/{job_id}")
}

/// The prefix of what a run of epoch `epoch` writes.
pub fn epoch_prefix(job_id: &str, epoch: i64) -> String {
    format!("jobs/{job_id}/e{epoch}")
}

/// The key of a training checkpoint written by epoch `epoch`: named by slot and episode, so
/// no key is ever written twice by one run.
pub fn checkpoint_key(job_id: &str, epoch: i64, slot: &str, episode: u64) -> String {
    format!(
        "{}/checkpoints/{slot}-{episode}.safetensors",
        epoch_prefix(job_id, epoch)
    )
}

/// The key of a replay-log segment written by epoch `epoch`.
pub fn segment_key(job_id: &str, epoch: i64, file_name: &str) -> String {
    format!("{}/replay/{file_name}", epoch_prefix(job_id, epoch))
}

/// The epoch prefix a key lies under, if it is one of [`epoch_prefix`]'s.
pub fn epoch_of_key(key: &str) -> Option<(String, i64)> {
    let mut parts = key.split('/');
    let (jobs, job, epoch) = (parts.next()?, parts.next()?, parts.next()?);
    let epoch = epoch.strip_prefix('e')?.parse().ok()?;
    (jobs == "jobs").then(|| (job.to_string(), epoch))
}

/// The key of an evaluation job's own copy of the checkpoint it evaluates.
pub fn eval_checkpoint_key(job_id: &str) -> String {
    format!("jobs/{job_id}/checkpoint.safetensors")
}

/// The key of an evaluation job's own copy of its ensemble's further checkpoint `index`
/// (0-based, in the order of the submission's `ensemble`).
pub fn eval_member_key(job_id: &str, index: usize) -> String {
    format!("jobs/{job_id}/ensemble/{index}.safetensors")
}

/// The key of a recorded evaluation's GIF.
pub fn replay_gif_key(job_id: &str) -> String {
    format!("jobs/{job_id}/replay.gif")
}

// ----- housekeeping: the objects of abandoned epochs ----------------------------------------
//
// A job resumes only from the epoch that wrote its `latest` checkpoint, so the objects of
// earlier epochs are kept only while a row names them (`scheduler::housekeeping` decides when
// to call these).

/// What a removal took away.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Removed {
    /// Objects deleted.
    pub objects: u64,
    /// Their bytes.
    pub bytes: u64,
}

/// The objects among `objects` (a listing of job `job_id`'s keys) that only abandoned epochs
/// own: written under an epoch before `newest` (the epoch of the job's `latest` checkpoint)
/// and named by no row (`referenced`). Keys outside an epoch (an evaluation's own copies, its
/// GIF) and other jobs' keys are never chosen.
pub fn abandoned_objects<'a>(
    objects: &'a [Stored],
    job_id: &str,
    newest: i64,
    referenced: &std::collections::BTreeSet<String>,
) -> Vec<&'a Stored> {
    objects
        .iter()
        .filter(|object| {
            epoch_of_key(&object.key).is_some_and(|(job, epoch)| job == job_id && epoch < newest)
        })
        .filter(|object| !referenced.contains(&object.key))
        .collect()
}

/// Deletions in flight at once during a removal.
const DELETES_IN_FLIGHT: usize = 8;

impl Artifacts {
    /// Deletes `objects` (a few at a time), counting them and their bytes; one already gone
    /// counts too, as its bytes are gone either way.
    pub async fn remove_all(&self, objects: &[&Stored]) -> Result<Removed, ArtifactError> {
        // Owned keys: a closure over borrowed ones is not general enough for `tokio::spawn`.
        let owned: Vec<(String, u64)> = objects.iter().map(|o| (o.key.clone(), o.size)).collect();
        let deleted: Vec<u64> = futures::stream::iter(owned)
            .map(|(key, size)| async move { self.delete(&key).await.map(|()| size) })
            .buffer_unordered(DELETES_IN_FLIGHT)
            .try_collect()
            .await?;
        Ok(Removed {
            objects: deleted.len() as u64,
            bytes: deleted.iter().sum(),
        })
    }
}

#[cfg(test)]
mod housekeeping_tests {
    use super::*;

    #[test]
    fn only_unreferenced_objects_of_older_epochs_are_abandoned() {
        let stored = |key: &str| Stored {
            key: key.to_string(),
            size: key.len() as u64,
        };
        let objects: Vec<Stored> = [
            "jobs/j/e1/replay/episode_00000001.seg",
            "jobs/j/e1/checkpoints/best-2.safetensors",
            "jobs/j/e2/checkpoints/latest-3.safetensors",
            "jobs/j/e3/checkpoints/latest-5.safetensors",
            "jobs/j/e4/replay/episode_00000005.seg",
            "jobs/j/checkpoint.safetensors",
            "jobs/other/e1/replay/episode_00000001.seg",
        ]
        .into_iter()
        .map(stored)
        .collect();
        let referenced = ["jobs/j/e1/checkpoints/best-2.safetensors"]
            .map(String::from)
            .into();
        let chosen: Vec<&str> = abandoned_objects(&objects, "j", 3, &referenced)
            .into_iter()
            .map(|o| o.key.as_str())
            .collect();
        assert_eq!(
            chosen,
            [
                "jobs/j/e1/replay/episode_00000001.seg",
                "jobs/j/e2/checkpoints/latest-3.safetensors"
            ]
        );
        assert!(abandoned_objects(&objects, "j", 1, &referenced).is_empty());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn files_round_trip_whole_or_in_parts() {
        let dir = tempfile::tempdir().unwrap();
        let artifacts = Artifacts::open(dir.path().join("store").to_str().unwrap()).unwrap();
        artifacts.check().await.unwrap();
        for size in [0usize, 5, PART_BYTES + PART_BYTES / 2 + 3] {
            let body: Vec<u8> = (0..size).map(|i| (i * 7 % 251) as u8).collect();
            let local = dir.path().join("in.bin");
            std::fs::write(&local, &body).unwrap();
            let key = checkpoint_key("j", 3, "latest", size as u64);
            let stored = artifacts.upload(&local, &key).await.unwrap();
            assert_eq!(
                stored,
                Stored {
                    key: key.clone(),
                    size: size as u64
                }
            );
            let back = dir.path().join("out/back.bin");
            assert_eq!(artifacts.download(&key, &back).await.unwrap(), size as u64);
            assert_eq!(std::fs::read(&back).unwrap(), body, "{size} bytes");
            assert!(!back.with_extension("partial").exists());
        }
        let listed = artifacts.list("jobs/j/e3/checkpoints").await.unwrap();
        assert_eq!(listed.len(), 3);
        artifacts.copy(&listed[0].key, "jobs/k/copy").await.unwrap();
        assert!(artifacts.exists("jobs/k/copy").await.unwrap());
        artifacts.delete_prefix("jobs/j").await.unwrap();
        assert!(artifacts.list("jobs/j").await.unwrap().is_empty());
        assert!(artifacts.exists("jobs/k/copy").await.unwrap());
        artifacts.delete("jobs/k/copy").await.unwrap();
        artifacts.delete("jobs/k/copy").await.unwrap();
    }

    /// An S3 store on a port nobody listens on: every request is refused at once, and
    /// `object_store` itself retries none.
    fn refusing_store(patience: Patience) -> Artifacts {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .unwrap()
            .port();
        let store = AmazonS3Builder::new()
            .with_endpoint(format!("http://127.0.0.1:{port}"))
            .with_allow_http(true)
            .with_bucket_name("kerb")
            .with_region("us-east-1")
            .with_access_key_id("kerb")
            .with_secret_access_key("kerb")
            .with_retry(RetryConfig {
                max_retries: 0,
                ..RetryConfig::default()
            })
            .build()
            .unwrap();
        Artifacts {
            store: Arc::new(store),
            root: Key::default(),
            description: format!("s3 on port {port}"),
            patience,
        }
    }

    #[tokio::test]
    async fn a_store_out_of_reach_is_tried_again_until_patience_runs_out() {
        let patience = Patience {
            give_up_after: Duration::from_millis(800),
            first_wait: Duration::from_millis(100),
            longest_wait: Duration::from_millis(200),
        };
        // Waits of 0.1, 0.2, 0.2 and 0.2 s fit in 0.8 s; a fifth would not.
        let started = std::time::Instant::now();
        let error = refusing_store(patience).exists("x").await.unwrap_err();
        let waited = started.elapsed();
        assert!(error.is_transient(), "{error}");
        assert!(
            waited >= Duration::from_millis(700) && waited < Duration::from_secs(5),
            "{waited:?}"
        );
        let started = std::time::Instant::now();
        // Neither a local file's error nor a store without patience waits.
        let error = refusing_store(patience)
            .upload(Path::new("/nonexistent"), "x")
            .await
            .unwrap_err();
        assert!(
            !error.is_transient(),
            "a missing local file is no outage: {error}"
        );
        refusing_store(Patience::NONE)
            .exists("x")
            .await
            .unwrap_err();
        assert!(started.elapsed() < Duration::from_millis(500));
    }

    #[test]
    fn keys_name_their_epoch() {
        let key = checkpoint_key("abc", 7, "best", 40);
        assert_eq!(key, "jobs/abc/e7/checkpoints/best-40.safetensors");
        assert_eq!(epoch_of_key(&key), Some(("abc".to_string(), 7)));
        assert_eq!(epoch_of_key("jobs/abc/checkpoint.safetensors"), None);
        assert_eq!(epoch_of_key("/data/jobs/abc/e7/x"), None);
    }

    #[test]
    fn unknown_schemes_are_refused() {
        for url in ["gs://bucket", "s3://", "http://host/x"] {
            assert!(
                matches!(Artifacts::open(url), Err(ArtifactError::UnsupportedUrl(_))),
                "{url}"
            );
        }
    }
}
