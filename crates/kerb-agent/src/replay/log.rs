//! The replay log: the buffer kept on disk as one append-only segment per training episode, so
//! a checkpoint at an episode boundary costs only what the episode added (a few MB), not the
//! whole buffer (hundreds of MB), and any boundary's buffer can be rebuilt byte for byte.
//!
//! A segment holds the frames and transitions stored since the previous segment, the buffer's
//! counters after them, and its layout; it is written only at an episode boundary, when no
//! n-step window is open, so the counters say everything else. Rebuilding at a boundary reads
//! back, newest first, the segments that still hold live frames or transitions, then replays
//! them oldest first into a fresh buffer. Segments nothing live refers to any more are deleted
//! after the checkpoint that no longer needs them is written.
//!
//! Segment file `episode_<n>.seg` (n zero-padded to 8 digits, the 0-based episode that added
//! it): the header of [`super::file`] with the magic `KERBRSEG`, then the body, little-endian:
//! the span (first and end frame id, first and end transition number, transitions alive after
//! it), the layout, the last next-state's plane ids, the frame bytes, then the transitions
//! (plane ids, action, return, discount) — span first so an index needs only the first bytes.

use super::file::{
    HEADER_LEN, Reader, Writer, checked_action, corrupt, open_body, seal, split_header,
};
use super::{ReplayBuffer, ReplayFileError, StoredTransition};
use crate::checkpoint::{CheckpointError, write_atomically};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use thiserror::Error;

const MAGIC: &[u8; 8] = b"KERBRSEG";
const VERSION: u32 = 1;
/// Bytes of a segment's span: five `u64`s at the start of the body.
const SPAN_LEN: usize = 5 * 8;
const EXTENSION: &str = "seg";

/// How far a buffer's contents reach: the next frame id and the transitions ever stored. A
/// checkpoint records it so a rebuilt buffer can be checked against the one it was taken from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayMark {
    /// Frame ids handed out so far.
    pub frames: u64,
    /// Transitions stored so far, evicted ones included.
    pub transitions: u64,
}

/// Why the replay log could not be written or read.
#[derive(Debug, Error)]
pub enum ReplayLogError {
    /// A file operation failed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A segment is damaged, foreign or inconsistent.
    #[error("replay segment {path}: {source}")]
    Segment {
        /// The segment file.
        path: PathBuf,
        /// What is wrong with it.
        source: ReplayFileError,
    },
    /// A segment could not be written.
    #[error("writing a replay segment: {0}")]
    Write(#[from] CheckpointError),
    /// A segment the rebuild needs is not there.
    #[error("the replay log lacks the segment of episode {0}")]
    Missing(u64),
    /// The segments do not add up to the buffer the checkpoint describes.
    #[error("the replay log does not match the checkpoint: {0}")]
    Mismatch(String),
    /// A segment was asked for while an n-step window is open (mid-episode).
    #[error("the replay buffer can be logged only between episodes")]
    NotAtBoundary,
}

/// What one segment covers: frame ids `frames.0..frames.1`, transition numbers
/// `transitions.0..transitions.1`, and the transitions alive in the buffer after it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Span {
    frames: (u64, u64),
    transitions: (u64, u64),
    alive: u64,
}

impl Span {
    fn write(&self, w: &mut Writer) {
        for v in [
            self.frames.0,
            self.frames.1,
            self.transitions.0,
            self.transitions.1,
            self.alive,
        ] {
            w.u64(v);
        }
    }

    fn read(r: &mut Reader) -> Result<Span, ReplayFileError> {
        let span = Span {
            frames: (r.u64()?, r.u64()?),
            transitions: (r.u64()?, r.u64()?),
            alive: r.u64()?,
        };
        if span.frames.0 > span.frames.1 || span.transitions.0 > span.transitions.1 {
            return Err(corrupt("a span ends before it begins"));
        }
        Ok(span)
    }
}

/// The oldest frame id and transition number a buffer still holds: what a rebuild must reach.
fn live_from(buffer: &ReplayBuffer) -> ReplayMark {
    ReplayMark {
        frames: buffer.next_frame - buffer.next_frame.min(buffer.frame_capacity as u64),
        transitions: buffer.stored_total - buffer.transitions.len() as u64,
    }
}

impl ReplayBuffer {
    /// Where this buffer's contents reach.
    pub fn mark(&self) -> ReplayMark {
        ReplayMark {
            frames: self.next_frame,
            transitions: self.stored_total,
        }
    }

    /// One segment file's bytes: what was stored since `since` (and is still held).
    fn segment_since(&self, since: ReplayMark) -> Result<Vec<u8>, ReplayLogError> {
        if !self.pending.is_empty() || self.previous_next.is_some() {
            return Err(ReplayLogError::NotAtBoundary);
        }
        let live = live_from(self);
        let span = Span {
            frames: (since.frames.max(live.frames), self.next_frame),
            transitions: (since.transitions.max(live.transitions), self.stored_total),
            alive: self.transitions.len() as u64,
        };
        let k = self.config.planes;
        let new_frames = (span.frames.1 - span.frames.0) as usize;
        let new_transitions = (span.transitions.1 - span.transitions.0) as usize;
        let mut w = Writer {
            out: Vec::with_capacity(
                256 + new_frames * self.config.plane_len + new_transitions * (16 * k + 9),
            ),
        };
        span.write(&mut w);
        self.write_layout(&mut w);
        w.ids(&self.pending_next, k);
        for id in span.frames.0..span.frames.1 {
            let at = self.slot(id);
            w.out
                .extend_from_slice(&self.frames[at..at + self.config.plane_len]);
        }
        for t in self
            .transitions
            .range(self.transitions.len() - new_transitions..)
        {
            w.ids(&t.state, k);
            w.ids(&t.next, k);
            w.u8(t.action);
            w.f32(t.ret);
            w.f32(t.discount);
        }
        Ok(seal(MAGIC, VERSION, &w.out))
    }
}

/// Rebuilds a buffer from segments given oldest first, keeping what lies in the live range of
/// the newest one.
struct Rebuild {
    buffer: ReplayBuffer,
    /// The live range: the oldest frame id and transition number kept.
    from: ReplayMark,
    /// How far the segments applied so far reach.
    reached: ReplayMark,
    action_count: usize,
}

impl Rebuild {
    /// Starts an empty buffer of `like`'s layout that reaches as far as `newest` does.
    fn new(like: &ReplayBuffer, newest: Span, action_count: usize) -> Rebuild {
        let mut buffer = like.empty_like();
        buffer.next_frame = newest.frames.1;
        buffer.stored_total = newest.transitions.1;
        let from = ReplayMark {
            frames: live_from(&buffer).frames,
            transitions: newest.transitions.1 - newest.alive,
        };
        buffer.frames = vec![0; (newest.frames.1 - from.frames) as usize * buffer.config.plane_len];
        Rebuild {
            buffer,
            from,
            reached: from,
            action_count,
        }
    }

    /// Applies one segment's body; it must begin at or before where the previous one ended.
    fn apply(&mut self, body: &[u8]) -> Result<(), ReplayFileError> {
        let mut r = Reader { rest: body };
        let span = Span::read(&mut r)?;
        let gap =
            span.frames.0 > self.reached.frames || span.transitions.0 > self.reached.transitions;
        if gap {
            return Err(corrupt(format!(
                "it starts at frame {} and transition {}, after the log's {} and {}",
                span.frames.0, span.transitions.0, self.reached.frames, self.reached.transitions
            )));
        }
        self.buffer.check_layout(&mut r)?;
        let b = &mut self.buffer;
        let (k, plane_len) = (b.config.planes, b.config.plane_len);
        b.pending_next = r.ids(k)?;
        let frame_count = (span.frames.1 - span.frames.0) as usize;
        let bytes = r.take(frame_count.saturating_mul(plane_len))?;
        for (id, plane) in (span.frames.0..).zip(bytes.chunks_exact(plane_len)) {
            if id >= self.from.frames && id < b.next_frame {
                let at = b.slot(id);
                b.frames[at..at + plane_len].copy_from_slice(plane);
            }
        }
        for number in span.transitions.0..span.transitions.1 {
            let t = StoredTransition {
                state: r.ids(k)?,
                next: r.ids(k)?,
                action: checked_action(r.u8()?, self.action_count)?,
                ret: r.f32()?,
                discount: r.f32()?,
            };
            if number >= self.from.transitions && number < b.stored_total {
                let t = StoredTransition {
                    state: b.live_ids(t.state)?,
                    next: b.live_ids(t.next)?,
                    ..t
                };
                b.transitions.push_back(t);
            }
        }
        if !r.rest.is_empty() {
            return Err(corrupt(format!("{} trailing bytes", r.rest.len())));
        }
        self.reached = ReplayMark {
            frames: self.reached.frames.max(span.frames.1),
            transitions: self.reached.transitions.max(span.transitions.1),
        };
        Ok(())
    }

    fn finish(self) -> Result<ReplayBuffer, ReplayLogError> {
        if self.reached != self.buffer.mark() {
            return Err(ReplayLogError::Mismatch(format!(
                "the segments reach {:?}, the newest says {:?}",
                self.reached,
                self.buffer.mark()
            )));
        }
        Ok(self.buffer)
    }
}

/// A run's replay log: a directory of segments, and what this process has logged so far.
#[derive(Debug)]
pub struct ReplayLog {
    dir: PathBuf,
    /// How far the logged segments reach.
    logged: ReplayMark,
    /// The spans of the segments on disk that a rebuild may need, by episode.
    spans: BTreeMap<u64, Span>,
}

impl ReplayLog {
    /// The log in `dir`, for a run that starts from an empty buffer: segments left there by an
    /// earlier run are deleted.
    pub fn create(dir: &Path) -> Result<ReplayLog, ReplayLogError> {
        let mut log = ReplayLog {
            dir: dir.to_path_buf(),
            logged: ReplayMark::default(),
            spans: BTreeMap::new(),
        };
        std::fs::create_dir_all(dir).map_err(io("create", dir))?;
        log.delete_where(|_| true)?;
        Ok(log)
    }

    /// The log in `dir` of a run resumed after `episodes` episodes, rebuilding `buffer` as it
    /// was at that boundary; `mark` (from the checkpoint) must be where the segments reach.
    /// Segments of later episodes (written before a crash, past the checkpoint) are deleted.
    /// On error the buffer is unchanged.
    pub fn resume(
        dir: &Path,
        episodes: u64,
        mark: ReplayMark,
        buffer: &mut ReplayBuffer,
        action_count: usize,
    ) -> Result<ReplayLog, ReplayLogError> {
        let mut log = ReplayLog {
            dir: dir.to_path_buf(),
            logged: mark,
            spans: BTreeMap::new(),
        };
        if episodes > 0 {
            let rebuilt = log.rebuild(episodes - 1, buffer, action_count)?;
            if rebuilt.mark() != mark {
                return Err(ReplayLogError::Mismatch(format!(
                    "the segments reach {:?}, the checkpoint says {mark:?}",
                    rebuilt.mark()
                )));
            }
            *buffer = rebuilt;
        } else {
            buffer.clear();
        }
        let oldest = log.spans.keys().next().copied().unwrap_or(episodes);
        log.delete_where(|e| e < oldest || e >= episodes)?;
        Ok(log)
    }

    /// How far the logged segments reach.
    pub fn mark(&self) -> ReplayMark {
        self.logged
    }

    /// Writes the segment of episode `episode` (0-based, just finished): everything `buffer`
    /// stored since the previous segment. Returns the bytes written.
    pub fn append(&mut self, episode: u64, buffer: &ReplayBuffer) -> Result<u64, ReplayLogError> {
        let bytes = buffer.segment_since(self.logged)?;
        let path = self.path(episode);
        write_atomically(&path, &bytes)?;
        let span =
            span_of_segment(&bytes).map_err(|source| ReplayLogError::Segment { path, source })?;
        self.spans.insert(episode, span);
        self.logged = buffer.mark();
        Ok(bytes.len() as u64)
    }

    /// Deletes the segments `buffer` no longer holds anything of. Call it only after the
    /// checkpoint of `buffer`'s boundary is written: earlier checkpoints need them.
    pub fn prune(&mut self, buffer: &ReplayBuffer) -> Result<(), ReplayLogError> {
        let live = live_from(buffer);
        let dead: Vec<u64> = self
            .spans
            .iter()
            .filter(|(_, s)| s.frames.1 <= live.frames && s.transitions.1 <= live.transitions)
            .map(|(&e, _)| e)
            .collect();
        for episode in dead {
            self.spans.remove(&episode);
            remove(&self.path(episode))?;
        }
        Ok(())
    }

    fn path(&self, episode: u64) -> PathBuf {
        self.dir.join(format!("episode_{episode:08}.{EXTENSION}"))
    }

    /// A buffer of `like`'s layout rebuilt from the segments up to episode `newest`'s; records
    /// their spans.
    fn rebuild(
        &mut self,
        newest: u64,
        like: &ReplayBuffer,
        action_count: usize,
    ) -> Result<ReplayBuffer, ReplayLogError> {
        let last = self.read_span(newest)?;
        let mut rebuild = Rebuild::new(like, last, action_count);
        let from = rebuild.from;
        let mut episode = newest;
        let mut spans = BTreeMap::from([(newest, last)]);
        let mut span = last;
        while span.frames.0 > from.frames || span.transitions.0 > from.transitions {
            episode = episode.checked_sub(1).ok_or_else(|| {
                ReplayLogError::Mismatch(
                    "the first segment begins after the buffer's oldest".into(),
                )
            })?;
            span = self.read_span(episode)?;
            spans.insert(episode, span);
        }
        for &e in spans.keys() {
            let path = self.path(e);
            let bytes = std::fs::read(&path).map_err(io("read", &path))?;
            open_body(&bytes, MAGIC, VERSION)
                .and_then(|body| rebuild.apply(body))
                .map_err(|source| ReplayLogError::Segment { path, source })?;
        }
        self.spans = spans;
        rebuild.finish()
    }

    /// The span of episode `episode`'s segment, from its first bytes.
    fn read_span(&self, episode: u64) -> Result<Span, ReplayLogError> {
        let path = self.path(episode);
        let mut head = [0u8; HEADER_LEN + SPAN_LEN];
        let read = std::fs::File::open(&path).and_then(|mut f| f.read_exact(&mut head));
        match read {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(ReplayLogError::Missing(episode))
            }
            Err(e) => Err(io("read", &path)(e)),
            Ok(()) => {
                span_of_segment(&head).map_err(|source| ReplayLogError::Segment { path, source })
            }
        }
    }

    /// Deletes the segment files whose episode `doomed` picks.
    fn delete_where(&mut self, doomed: impl Fn(u64) -> bool) -> Result<(), ReplayLogError> {
        let entries = std::fs::read_dir(&self.dir).map_err(io("list", &self.dir))?;
        for entry in entries {
            let path = entry.map_err(io("list", &self.dir))?.path();
            if let Some(episode) = episode_of(&path)
                && doomed(episode)
            {
                self.spans.remove(&episode);
                remove(&path)?;
            }
        }
        Ok(())
    }
}

/// The episode a segment file's name gives, if it is one.
fn episode_of(path: &Path) -> Option<u64> {
    if path.extension()? != EXTENSION {
        return None;
    }
    path.file_stem()?
        .to_str()?
        .strip_prefix("episode_")?
        .parse()
        .ok()
}

/// The span at the start of a segment (whole or only its first bytes; the magic and version
/// are checked, the checksum only when the whole body is read).
fn span_of_segment(bytes: &[u8]) -> Result<Span, ReplayFileError> {
    let (_, body) = split_header(bytes, MAGIC, VERSION)?;
    Span::read(&mut Reader { rest: body })
}

fn io(action: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> ReplayLogError {
    let path = path.to_path_buf();
    move |source| ReplayLogError::Io {
        action,
        path,
        source,
    }
}

fn remove(path: &Path) -> Result<(), ReplayLogError> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io("delete", path)(e)),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ReplaySampling;
    use crate::replay::{Batch, ReplayConfig};
    use kerb_env::Pcg64;

    const ACTIONS: usize = 5;

    fn config(capacity: usize) -> ReplayConfig {
        ReplayConfig {
            capacity,
            planes: 2,
            plane_len: 3,
            n_step: 3,
            gamma: 0.9,
            sampling: ReplaySampling::Uniform,
        }
    }

    /// Episode `e`'s steps, pushed; episodes have 1 to 9 steps, every third ends terminal.
    fn play(b: &mut ReplayBuffer, e: u64) {
        let steps = 1 + (e * 7 % 9) as u8;
        let state = |t: u8| {
            let f = (e as u8).wrapping_mul(31).wrapping_add(t);
            vec![f, f ^ 1, 7, f.wrapping_add(1), f ^ 3, 9]
        };
        for t in 0..steps {
            let end = t + 1 == steps;
            let action = usize::from(t) % ACTIONS;
            b.push(
                &state(t),
                action,
                f64::from(t),
                &state(t + 1),
                end && e.is_multiple_of(3),
                end,
            )
            .unwrap();
        }
    }

    /// Plays episodes `from..to`, logging and pruning after each, as the trainer does.
    fn train(b: &mut ReplayBuffer, log: &mut ReplayLog, from: u64, to: u64) {
        for e in from..to {
            play(b, e);
            log.append(e, b).unwrap();
            log.prune(b).unwrap();
        }
    }

    fn draws(b: &ReplayBuffer) -> Vec<Batch> {
        let mut rng = Pcg64::from_seed(9);
        (0..4)
            .map(|_| {
                let mut out = Batch::default();
                b.sample_into(3, &mut rng, &mut out).unwrap();
                out
            })
            .collect()
    }

    fn segment_files(dir: &Path) -> usize {
        std::fs::read_dir(dir)
            .unwrap()
            .filter(|e| episode_of(&e.as_ref().unwrap().path()).is_some())
            .count()
    }

    #[test]
    fn a_buffer_rebuilt_at_any_boundary_continues_exactly() {
        // Capacity 6 wraps the rings many times over 40 episodes; 1000 never evicts.
        for capacity in [6, 1000] {
            let tmp = tempfile::tempdir().unwrap();
            let mut whole = ReplayBuffer::new(config(capacity)).unwrap();
            let mut log = ReplayLog::create(&tmp.path().join("whole")).unwrap();
            let mut at = Vec::new();
            for e in 0..40 {
                train(&mut whole, &mut log, e, e + 1);
                at.push((whole.to_bytes(), whole.mark()));
            }
            for cut in [1u64, 2, 7, 23, 39] {
                let dir = tmp.path().join(format!("cut{cut}"));
                let mut first = ReplayBuffer::new(config(capacity)).unwrap();
                train(&mut first, &mut ReplayLog::create(&dir).unwrap(), 0, cut);
                let (bytes, mark) = &at[cut as usize - 1];
                let mut resumed = ReplayBuffer::new(config(capacity)).unwrap();
                let mut log = ReplayLog::resume(&dir, cut, *mark, &mut resumed, ACTIONS).unwrap();
                assert_eq!(&resumed.to_bytes(), bytes, "capacity {capacity}, cut {cut}");
                train(&mut resumed, &mut log, cut, 40);
                assert_eq!(
                    resumed.to_bytes(),
                    at[39].0,
                    "capacity {capacity}, cut {cut}"
                );
                assert_eq!(draws(&resumed), draws(&whole));
            }
            if capacity == 6 {
                // Only the segments that still hold live frames stay on disk.
                assert!(segment_files(&tmp.path().join("whole")) <= 6);
            }
        }
    }

    #[test]
    fn segments_hold_only_what_the_episode_added() {
        let tmp = tempfile::tempdir().unwrap();
        let mut b = ReplayBuffer::new(config(1000)).unwrap();
        let mut log = ReplayLog::create(tmp.path()).unwrap();
        train(&mut b, &mut log, 0, 10);
        let before = b.mark();
        play(&mut b, 10);
        let added = (b.mark().frames - before.frames) as usize * 3;
        let written = log.append(10, &b).unwrap() as usize;
        let transitions = (b.mark().transitions - before.transitions) as usize;
        assert_eq!(
            written,
            HEADER_LEN + SPAN_LEN + 41 + 16 + added + transitions * 41
        );
    }

    #[test]
    fn a_missing_damaged_or_mismatched_log_is_an_error_and_leaves_the_buffer_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let mut b = ReplayBuffer::new(config(1000)).unwrap();
        let mut log = ReplayLog::create(dir).unwrap();
        train(&mut b, &mut log, 0, 6);
        let mark = b.mark();
        let mut target = ReplayBuffer::new(config(1000)).unwrap();
        play(&mut target, 0);
        let untouched = target.to_bytes();
        let resume = |target: &mut ReplayBuffer, mark| {
            ReplayLog::resume(dir, 6, mark, target, ACTIONS).map(|_| ())
        };

        let wrong = ReplayMark {
            frames: mark.frames + 1,
            ..mark
        };
        assert!(matches!(
            resume(&mut target, wrong),
            Err(ReplayLogError::Mismatch(_))
        ));
        let third = dir.join("episode_00000003.seg");
        let good = std::fs::read(&third).unwrap();
        let mut flipped = good.clone();
        flipped[HEADER_LEN + SPAN_LEN + 50] ^= 4;
        std::fs::write(&third, &flipped).unwrap();
        assert!(matches!(
            resume(&mut target, mark),
            Err(ReplayLogError::Segment {
                source: ReplayFileError::Checksum,
                ..
            })
        ));
        std::fs::remove_file(&third).unwrap();
        assert!(matches!(
            resume(&mut target, mark),
            Err(ReplayLogError::Missing(3))
        ));
        assert_eq!(target.to_bytes(), untouched);
        let mut other = config(1000);
        other.n_step = 2;
        std::fs::write(&third, &good).unwrap();
        let mut foreign = ReplayBuffer::new(other).unwrap();
        assert!(matches!(
            resume(&mut foreign, mark),
            Err(ReplayLogError::Segment {
                source: ReplayFileError::Layout { .. },
                ..
            })
        ));
        resume(&mut target, mark).unwrap();
        assert_eq!(target.to_bytes(), b.to_bytes());
    }

    #[test]
    fn only_a_boundary_can_be_logged_and_a_fresh_log_forgets_old_segments() {
        let tmp = tempfile::tempdir().unwrap();
        let mut b = ReplayBuffer::new(config(100)).unwrap();
        let mut log = ReplayLog::create(tmp.path()).unwrap();
        train(&mut b, &mut log, 0, 3);
        let state = [1u8; 6];
        b.push(&state, 0, 1.0, &state, false, false).unwrap();
        assert!(matches!(
            log.append(3, &b),
            Err(ReplayLogError::NotAtBoundary)
        ));
        assert_eq!(segment_files(tmp.path()), 3);
        ReplayLog::create(tmp.path()).unwrap();
        assert_eq!(segment_files(tmp.path()), 0);
    }
}
