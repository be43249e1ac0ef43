//! The replay buffer's own binary file, so that a resumed run trains on exactly the
//! transitions (and the open n-step window) the uninterrupted run would have.
//!
//! Layout, little-endian: the magic `KERBRPLY`, a `u32` version, the body's length (`u64`) and
//! its FNV-1a checksum (`u64`), then the body: the layout (capacity, planes, plane bytes,
//! n-step, γ, sampling), the frame ring (next id, bytes), the transitions (plane ids, action,
//! return, discount), the previous next-state ids, the waiting n-step steps and their next
//! state. Every count and id is checked against the layout before anything is indexed, so a
//! damaged file is an error, never a panic or a buffer that reads the wrong frames.

use super::{MAX_STACK, Pending, ReplayBuffer, StoredTransition};
use crate::config::ReplaySampling;
use std::collections::VecDeque;
use thiserror::Error;

const MAGIC: &[u8; 8] = b"KERBRPLY";
const VERSION: u32 = 1;
pub(super) const HEADER_LEN: usize = 8 + 4 + 8 + 8;

/// Why a replay file could not be read.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ReplayFileError {
    /// The file does not start with the replay magic.
    #[error("not a kerb replay file")]
    Magic,
    /// The file is a replay file of another format version.
    #[error("replay file version {found} is not supported (expected {expected})")]
    Version {
        /// The version the file has.
        found: u32,
        /// The version this build reads.
        expected: u32,
    },
    /// The file is shorter or longer than its header says.
    #[error("replay file has {got} body bytes, its header says {expected}")]
    Length {
        /// Bytes the header announces.
        expected: u64,
        /// Bytes present.
        got: u64,
    },
    /// The body does not match its checksum.
    #[error("replay file checksum mismatch (damaged file)")]
    Checksum,
    /// The body ends before a field it announces.
    #[error("replay file body is truncated")]
    Truncated,
    /// The file was written for a buffer of another layout.
    #[error("replay file layout {file} differs from the agent's {agent}")]
    Layout {
        /// What the file holds.
        file: String,
        /// What the agent expects.
        agent: String,
    },
    /// A field is out of range for the layout.
    #[error("replay file is inconsistent: {0}")]
    Corrupt(String),
}

pub(super) fn corrupt(message: impl Into<String>) -> ReplayFileError {
    ReplayFileError::Corrupt(message.into())
}

/// FNV-1a over 8-byte words (then the tail bytes): cheap enough for tens of megabytes of
/// frames and catches the flipped or lost bytes a length check misses.
fn checksum(bytes: &[u8]) -> u64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let (words, tail) = bytes.as_chunks::<8>();
    for word in words {
        hash = (hash ^ u64::from_le_bytes(*word)).wrapping_mul(PRIME);
    }
    for &b in tail {
        hash = (hash ^ u64::from(b)).wrapping_mul(PRIME);
    }
    hash
}

fn sampling_code(s: ReplaySampling) -> u8 {
    match s {
        ReplaySampling::Uniform => 0,
        ReplaySampling::RecencyWeighted => 1,
    }
}

/// Appends little-endian fields to a byte vector.
pub(super) struct Writer {
    pub(super) out: Vec<u8>,
}

impl Writer {
    pub(super) fn u8(&mut self, v: u8) {
        self.out.push(v);
    }

    pub(super) fn u64(&mut self, v: u64) {
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(super) fn f32(&mut self, v: f32) {
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(super) fn f64(&mut self, v: f64) {
        self.out.extend_from_slice(&v.to_le_bytes());
    }

    pub(super) fn ids(&mut self, ids: &[u64; MAX_STACK], planes: usize) {
        for &id in &ids[..planes] {
            self.u64(id);
        }
    }
}

/// Reads little-endian fields from a byte slice; running out is [`ReplayFileError::Truncated`].
pub(super) struct Reader<'a> {
    pub(super) rest: &'a [u8],
}

impl<'a> Reader<'a> {
    pub(super) fn take(&mut self, n: usize) -> Result<&'a [u8], ReplayFileError> {
        if n > self.rest.len() {
            return Err(ReplayFileError::Truncated);
        }
        let (head, tail) = self.rest.split_at(n);
        self.rest = tail;
        Ok(head)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], ReplayFileError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    pub(super) fn u8(&mut self) -> Result<u8, ReplayFileError> {
        Ok(self.array::<1>()?[0])
    }

    pub(super) fn u64(&mut self) -> Result<u64, ReplayFileError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    pub(super) fn f32(&mut self) -> Result<f32, ReplayFileError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    pub(super) fn f64(&mut self) -> Result<f64, ReplayFileError> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// A count of items of `item_len` bytes each, refused if the rest cannot hold them (so a
    /// damaged count cannot make the reader allocate wildly).
    pub(super) fn count(&mut self, item_len: usize, max: usize) -> Result<usize, ReplayFileError> {
        let n = self.u64()?;
        if n > max as u64 {
            return Err(corrupt(format!("count {n} exceeds {max}")));
        }
        let n = n as usize;
        if n.saturating_mul(item_len) > self.rest.len() {
            return Err(ReplayFileError::Truncated);
        }
        Ok(n)
    }

    pub(super) fn ids(&mut self, planes: usize) -> Result<[u64; MAX_STACK], ReplayFileError> {
        let mut ids = [0u64; MAX_STACK];
        for id in &mut ids[..planes] {
            *id = self.u64()?;
        }
        Ok(ids)
    }
}

impl ReplayBuffer {
    /// The whole buffer as a replay file: layout, frames, transitions and the open n-step
    /// window.
    pub fn to_bytes(&self) -> Vec<u8> {
        let k = self.config.planes;
        let mut w = Writer {
            out: Vec::with_capacity(self.frames.len() + self.transitions.len() * (16 * k + 9)),
        };
        self.write_layout(&mut w);
        w.u64(self.next_frame);
        w.u64(self.frames.len() as u64);
        w.out.extend_from_slice(&self.frames);
        w.u64(self.transitions.len() as u64);
        for t in &self.transitions {
            w.ids(&t.state, k);
            w.ids(&t.next, k);
            w.u8(t.action);
            w.f32(t.ret);
            w.f32(t.discount);
        }
        match &self.previous_next {
            Some(ids) => {
                w.u8(1);
                w.ids(ids, k);
            }
            None => w.u8(0),
        }
        w.u64(self.pending.len() as u64);
        for p in &self.pending {
            w.ids(&p.state, k);
            w.u8(p.action);
            w.f64(p.reward);
        }
        w.ids(&self.pending_next, k);

        seal(MAGIC, VERSION, &w.out)
    }

    pub(super) fn write_layout(&self, w: &mut Writer) {
        let c = &self.config;
        w.u64(c.capacity as u64);
        w.u64(c.planes as u64);
        w.u64(c.plane_len as u64);
        w.u64(c.n_step as u64);
        w.f64(c.gamma);
        w.u8(sampling_code(c.sampling));
    }

    /// Replaces this buffer's contents with a replay file's. The file must have been written
    /// by a buffer of the same layout, and every stored action must be below `action_count`.
    /// On error the buffer is unchanged.
    pub fn restore_from_bytes(
        &mut self,
        bytes: &[u8],
        action_count: usize,
    ) -> Result<(), ReplayFileError> {
        let body = open_body(bytes, MAGIC, VERSION)?;
        let mut fresh = self.empty_like();
        fresh.read_body(&mut Reader { rest: body }, action_count)?;
        // A snapshot does not say how many transitions came before it; numbering restarts.
        fresh.stored_total = fresh.transitions.len() as u64;
        *self = fresh;
        Ok(())
    }

    fn read_body(&mut self, r: &mut Reader, action_count: usize) -> Result<(), ReplayFileError> {
        self.check_layout(r)?;
        let k = self.config.planes;
        self.next_frame = r.u64()?;
        let frames_len = r.count(1, usize::MAX)?;
        let stored = self.next_frame.min(self.frame_capacity as u64) as usize;
        if stored.checked_mul(self.config.plane_len) != Some(frames_len) {
            return Err(corrupt(format!(
                "{frames_len} frame bytes for {stored} frames"
            )));
        }
        self.frames = r.take(frames_len)?.to_vec();

        let n = r.count(16 * k + 9, self.config.capacity)?;
        self.transitions = VecDeque::with_capacity(n);
        for _ in 0..n {
            let t = StoredTransition {
                state: self.live_ids(r.ids(k)?)?,
                next: self.live_ids(r.ids(k)?)?,
                action: checked_action(r.u8()?, action_count)?,
                ret: r.f32()?,
                discount: r.f32()?,
            };
            self.transitions.push_back(t);
        }
        self.previous_next = match r.u8()? {
            0 => None,
            1 => Some(r.ids(k)?),
            flag => return Err(corrupt(format!("flag {flag}"))),
        };
        let waiting = r.count(8 * k + 9, self.config.n_step - 1)?;
        for _ in 0..waiting {
            let p = Pending {
                state: self.live_ids(r.ids(k)?)?,
                action: checked_action(r.u8()?, action_count)?,
                reward: r.f64()?,
            };
            self.pending.push_back(p);
        }
        let pending_next = r.ids(k)?;
        // Only read while steps wait; after a flush it may name long-evicted frames.
        self.pending_next = if self.pending.is_empty() {
            pending_next
        } else {
            self.live_ids(pending_next)?
        };
        if !r.rest.is_empty() {
            return Err(corrupt(format!("{} trailing bytes", r.rest.len())));
        }
        Ok(())
    }

    pub(super) fn check_layout(&self, r: &mut Reader) -> Result<(), ReplayFileError> {
        let file = (
            r.u64()?,
            r.u64()?,
            r.u64()?,
            r.u64()?,
            r.f64()?.to_bits(),
            r.u8()?,
        );
        let c = &self.config;
        let agent = (
            c.capacity as u64,
            c.planes as u64,
            c.plane_len as u64,
            c.n_step as u64,
            c.gamma.to_bits(),
            sampling_code(c.sampling),
        );
        if file == agent {
            return Ok(());
        }
        let describe = |(cap, planes, len, n, gamma, s): (u64, u64, u64, u64, u64, u8)| {
            format!(
                "capacity {cap}, {planes}×{len} bytes, n-step {n}, γ {}, sampling {s}",
                f64::from_bits(gamma)
            )
        };
        Err(ReplayFileError::Layout {
            file: describe(file),
            agent: describe(agent),
        })
    }

    /// The ids unchanged if each names a frame still in the ring.
    pub(super) fn live_ids(
        &self,
        ids: [u64; MAX_STACK],
    ) -> Result<[u64; MAX_STACK], ReplayFileError> {
        match ids[..self.config.planes]
            .iter()
            .find(|&&id| self.frame(id).is_none())
        {
            Some(id) => Err(corrupt(format!("frame id {id} is not stored"))),
            None => Ok(ids),
        }
    }
}

pub(super) fn checked_action(action: u8, action_count: usize) -> Result<u8, ReplayFileError> {
    if usize::from(action) < action_count {
        Ok(action)
    } else {
        Err(corrupt(format!("action {action}")))
    }
}

/// A file of `magic` and `version` around `body`: the header (magic, version, the body's
/// length and checksum), then the body.
pub(super) fn seal(magic: &[u8; 8], version: u32, body: &[u8]) -> Vec<u8> {
    let mut file = Vec::with_capacity(HEADER_LEN + body.len());
    file.extend_from_slice(magic);
    file.extend_from_slice(&version.to_le_bytes());
    file.extend_from_slice(&(body.len() as u64).to_le_bytes());
    file.extend_from_slice(&checksum(body).to_le_bytes());
    file.extend_from_slice(body);
    file
}

/// The body of a file written by [`seal`] after the header's magic, version, length and
/// checksum agree.
pub(super) fn open_body<'a>(
    bytes: &'a [u8],
    magic: &[u8; 8],
    version: u32,
) -> Result<&'a [u8], ReplayFileError> {
    let (header, body) = split_header(bytes, magic, version)?;
    if body.len() as u64 != header.body_len {
        return Err(ReplayFileError::Length {
            expected: header.body_len,
            got: body.len() as u64,
        });
    }
    if checksum(body) != header.checksum {
        return Err(ReplayFileError::Checksum);
    }
    Ok(body)
}

/// What a file's header announces about its body.
pub(super) struct Header {
    body_len: u64,
    checksum: u64,
}

/// The header, once its magic and version are the expected ones, and the bytes after it
/// (the whole body, or only its start when only the start was read).
pub(super) fn split_header<'a>(
    bytes: &'a [u8],
    magic: &[u8; 8],
    version: u32,
) -> Result<(Header, &'a [u8]), ReplayFileError> {
    let mut r = Reader { rest: bytes };
    let header = r.take(HEADER_LEN).map_err(|_| ReplayFileError::Magic)?;
    let mut h = Reader { rest: header };
    if h.array::<8>()? != *magic {
        return Err(ReplayFileError::Magic);
    }
    let found = u32::from_le_bytes(h.array()?);
    if found != version {
        return Err(ReplayFileError::Version {
            found,
            expected: version,
        });
    }
    let header = Header {
        body_len: h.u64()?,
        checksum: h.u64()?,
    };
    Ok((header, r.rest))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::{Batch, ReplayConfig};
    use kerb_env::rng::Pcg64;

    fn config(sampling: ReplaySampling) -> ReplayConfig {
        ReplayConfig {
            capacity: 6,
            planes: 2,
            plane_len: 3,
            n_step: 3,
            gamma: 0.9,
            sampling,
        }
    }

    /// Pushes steps `from..to` of a stream with an episode end every 7 steps, so the frame
    /// ring wraps and the n-step window is open at most cut points.
    fn push_steps(b: &mut ReplayBuffer, from: u8, to: u8) {
        let state = |t: u8| vec![t, t ^ 1, 7, t.wrapping_add(1), t ^ 3, 9];
        for t in from..to {
            let end = t % 7 == 6;
            b.push(
                &state(t),
                usize::from(t % 5),
                f64::from(t) * 0.5,
                &state(t + 1),
                end && t % 2 == 0,
                end,
            )
            .unwrap();
        }
    }

    fn draws(b: &ReplayBuffer, seed: u64) -> Vec<Batch> {
        let mut rng = Pcg64::from_seed(seed);
        (0..5)
            .map(|_| {
                let mut out = Batch::default();
                b.sample_into(3, &mut rng, &mut out).unwrap();
                out
            })
            .collect()
    }

    #[test]
    fn a_restored_buffer_continues_exactly_like_the_original() {
        for sampling in [ReplaySampling::Uniform, ReplaySampling::RecencyWeighted] {
            for cut in [2, 5, 19, 30] {
                let mut original = ReplayBuffer::new(config(sampling)).unwrap();
                push_steps(&mut original, 0, cut);
                let bytes = original.to_bytes();
                let mut restored = ReplayBuffer::new(config(sampling)).unwrap();
                restored.restore_from_bytes(&bytes, 5).unwrap();
                assert_eq!(restored.to_bytes(), bytes);
                push_steps(&mut original, cut, 45);
                push_steps(&mut restored, cut, 45);
                assert_eq!(restored.to_bytes(), original.to_bytes(), "cut {cut}");
                assert_eq!(draws(&restored, 4), draws(&original, 4));
            }
        }
    }

    #[test]
    fn damaged_files_are_errors_and_leave_the_buffer_alone() {
        let mut b = ReplayBuffer::new(config(ReplaySampling::Uniform)).unwrap();
        push_steps(&mut b, 0, 12);
        let good = b.to_bytes();
        let mut target = ReplayBuffer::new(config(ReplaySampling::Uniform)).unwrap();
        push_steps(&mut target, 0, 3);
        let before = target.to_bytes();

        let mut flipped = good.clone();
        flipped[HEADER_LEN + 60] ^= 0x10;
        let mut version = good.clone();
        version[8] = 9;
        let cases = [
            (good[..good.len() - 1].to_vec(), "truncated"),
            (good[..10].to_vec(), "header"),
            (flipped, "flipped"),
            (version, "version"),
            (b"not a replay".to_vec(), "magic"),
        ];
        for (bytes, name) in cases {
            assert!(target.restore_from_bytes(&bytes, 5).is_err(), "{name}");
            assert_eq!(target.to_bytes(), before, "{name}");
        }
        // A consistent header over an inconsistent body (here a too-small action table).
        assert!(matches!(
            target.restore_from_bytes(&good, 2),
            Err(ReplayFileError::Corrupt(_))
        ));
        let mut other = config(ReplaySampling::Uniform);
        other.n_step = 2;
        let mut wrong = ReplayBuffer::new(other).unwrap();
        assert!(matches!(
            wrong.restore_from_bytes(&good, 5),
            Err(ReplayFileError::Layout { .. })
        ));
    }

    #[test]
    fn forged_ids_and_counts_are_caught_by_validation() {
        let mut b = ReplayBuffer::new(config(ReplaySampling::Uniform)).unwrap();
        push_steps(&mut b, 0, 4);
        // Re-sign a body whose first transition names a frame that was never stored.
        let mut body = b.to_bytes()[HEADER_LEN..].to_vec();
        let frames_at = 5 * 8 + 1 + 8;
        let frames_len = u64::from_le_bytes(body[frames_at..frames_at + 8].try_into().unwrap());
        let first_id = frames_at + 8 + frames_len as usize + 8;
        body[first_id..first_id + 8].copy_from_slice(&999u64.to_le_bytes());
        let mut file = b.to_bytes()[..HEADER_LEN].to_vec();
        file[20..28].copy_from_slice(&checksum(&body).to_le_bytes());
        file.extend_from_slice(&body);
        let err = b.clone().restore_from_bytes(&file, 5).unwrap_err();
        assert_eq!(err, corrupt("frame id 999 is not stored"));
    }
}
