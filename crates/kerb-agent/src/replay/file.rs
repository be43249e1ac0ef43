//! The binary plumbing of the replay log's segments ([`super::log`]): little-endian fields
//! written and read, a sealed header (magic, version, the body's length and its FNV-1a
//! checksum), and the checks of a layout, a frame id and an action against the buffer, so
//! that a damaged segment is an error, never a panic or a buffer that reads the wrong frames.

use super::{MAX_STACK, ReplayBuffer};
use crate::config::ReplaySampling;
use thiserror::Error;

/// The magic and version of [`ReplayBuffer::to_bytes`]'s image.
#[cfg(test)]
const MAGIC: &[u8; 8] = b"KERBRPLY";
#[cfg(test)]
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

    pub(super) fn ids(&mut self, planes: usize) -> Result<[u64; MAX_STACK], ReplayFileError> {
        let mut ids = [0u64; MAX_STACK];
        for id in &mut ids[..planes] {
            *id = self.u64()?;
        }
        Ok(ids)
    }
}

impl ReplayBuffer {
    /// The whole buffer as bytes: layout, frames, transitions and the open n-step window. The
    /// log's tests compare buffers by it.
    #[cfg(test)]
    pub(crate) fn to_bytes(&self) -> Vec<u8> {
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
