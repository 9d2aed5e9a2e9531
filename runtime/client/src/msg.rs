//! Message layouts. Sizes are fixed at compile time (shared memory holds whole messages);
//! the camera frame has a maximum size and the observation says which part is used.

use iceoryx2::prelude::ZeroCopySend;

/// `"M2TK"` little-endian: every message's first four bytes.
pub const MAGIC: u32 = u32::from_le_bytes(*b"M2TK");
/// Bumped whenever a layout below changes.
pub const LAYOUT_VERSION: u16 = 1;
/// Joint values per observation and per action step (2 arms × (6 joints + gripper)).
pub const JOINTS: usize = 14;
/// Action steps per chunk.
pub const CHUNK_STEPS: usize = 8;
/// Largest camera frame, pixels (the paper's D435 at 640 × 480).
pub const MAX_FRAME_WIDTH: usize = 640;
/// See [`MAX_FRAME_WIDTH`].
pub const MAX_FRAME_HEIGHT: usize = 480;
/// Largest frame, bytes (RGB).
pub const MAX_FRAME_BYTES: usize = MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT * 3;
/// Longest instruction text, UTF-8 bytes.
pub const MAX_INSTRUCTION_BYTES: usize = 256;
/// Stages timed in [`ChunkMsg::stage_us`] and [`HealthMsg::last_stage_us`]:
/// preprocess, vision, projector, prefill, decode, M²Tok decode, total.
pub const STAGES: usize = 7;

/// Message kinds.
#[repr(u16)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// [`ObservationMsg`]
    Observation = 1,
    /// [`ChunkMsg`]
    Chunk = 2,
    /// [`HealthMsg`]
    Health = 3,
}

/// The first 12 bytes of every message.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, ZeroCopySend)]
pub struct Header {
    /// [`MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub version: u16,
    /// [`Kind`] as u16.
    pub kind: u16,
    /// Size of the whole message, bytes.
    pub size: u32,
}

/// Why a received message was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// Not one of our messages, or another layout version or kind or size.
    #[error(
        "message layout differs: got magic {magic:#x}, version {version}, kind {kind}, size {size}; expected version {LAYOUT_VERSION}, kind {want_kind}, size {want_size}"
    )]
    Mismatch {
        /// Magic found.
        magic: u32,
        /// Version found.
        version: u16,
        /// Kind found.
        kind: u16,
        /// Size found.
        size: u32,
        /// Kind expected.
        want_kind: u16,
        /// Size expected.
        want_size: u32,
    },
    /// A field is out of its range (frame larger than the maximum, text too long, …).
    #[error("{0}")]
    Field(String),
}

impl Header {
    /// The header of a message of `kind` and `size` bytes.
    pub const fn new(kind: Kind, size: usize) -> Self {
        Header {
            magic: MAGIC,
            version: LAYOUT_VERSION,
            kind: kind as u16,
            size: size as u32,
        }
    }

    /// Checks magic, version, kind and size.
    pub fn check(&self, kind: Kind, size: usize) -> Result<(), LayoutError> {
        if self.magic == MAGIC
            && self.version == LAYOUT_VERSION
            && self.kind == kind as u16
            && self.size as usize == size
        {
            Ok(())
        } else {
            Err(LayoutError::Mismatch {
                magic: self.magic,
                version: self.version,
                kind: self.kind,
                size: self.size,
                want_kind: kind as u16,
                want_size: size as u32,
            })
        }
    }
}

/// One observation from the robot: sequence number, capture time, joints, instruction,
/// camera frame. Written in place into shared memory by the client.
#[repr(C)]
#[derive(Clone, Copy, ZeroCopySend)]
#[type_name("M2TokObservation")]
pub struct ObservationMsg {
    /// Layout check.
    pub header: Header,
    /// Frame width used, pixels (≤ [`MAX_FRAME_WIDTH`]).
    pub frame_width: u32,
    /// Sequence number, increasing per client.
    pub seq: u64,
    /// Capture time, ns on `CLOCK_MONOTONIC`.
    pub capture_ns: u64,
    /// Frame height used, pixels (≤ [`MAX_FRAME_HEIGHT`]).
    pub frame_height: u32,
    /// Instruction bytes used.
    pub instruction_len: u32,
    /// Joint positions: left arm's 6 joints + gripper, then the right arm's (rad; grippers
    /// as normalised opening).
    pub qpos: [f32; JOINTS],
    /// Instruction text, UTF-8 (the daemon re-tokenizes only when it changes).
    pub instruction: [u8; MAX_INSTRUCTION_BYTES],
    /// RGB frame, row-major, `frame_height × frame_width × 3` bytes used.
    pub frame: [u8; MAX_FRAME_BYTES],
}

/// One action chunk from the daemon.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("M2TokChunk")]
pub struct ChunkMsg {
    /// Layout check.
    pub header: Header,
    /// Non-zero if the policy failed on this observation (the chunk is then not valid).
    pub error: u32,
    /// Sequence number of the observation it answers.
    pub obs_seq: u64,
    /// Capture time of that observation, ns (`CLOCK_MONOTONIC`).
    pub obs_capture_ns: u64,
    /// When the daemon received it, ns.
    pub received_ns: u64,
    /// When the chunk was published, ns.
    pub published_ns: u64,
    /// Per-stage time, µs (see [`STAGES`]).
    pub stage_us: [f32; STAGES],
    /// Absolute joint targets, `[step][joint]`.
    pub actions: [[f32; JOINTS]; CHUNK_STEPS],
}

/// Daemon health, published at a fixed rate.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("M2TokHealth")]
pub struct HealthMsg {
    /// Layout check.
    pub header: Header,
    /// 0 running, 1 holding (late, stale or bad input), 2 e-stopped.
    pub state: u32,
    /// Heartbeat counter.
    pub heartbeat: u64,
    /// Publication time, ns.
    pub now_ns: u64,
    /// Policy steps run.
    pub steps: u64,
    /// Steps that missed their deadline.
    pub deadline_misses: u64,
    /// Observations refused as bad input.
    pub bad_inputs: u64,
    /// Last step's stage times, µs.
    pub last_stage_us: [f32; STAGES],
}

impl core::fmt::Debug for ObservationMsg {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        // The frame is 900 KB: print only its geometry.
        f.debug_struct("ObservationMsg")
            .field("header", &self.header)
            .field("seq", &self.seq)
            .field("capture_ns", &self.capture_ns)
            .field(
                "frame",
                &format_args!("{}×{}", self.frame_width, self.frame_height),
            )
            .field("qpos", &self.qpos)
            .field("instruction_len", &self.instruction_len)
            .finish()
    }
}

impl ObservationMsg {
    /// Size of the message, bytes.
    pub const SIZE: usize = core::mem::size_of::<ObservationMsg>();

    /// Checks the header and the used sizes; returns the frame bytes and instruction.
    pub fn validate(&self) -> Result<(&[u8], &str), LayoutError> {
        self.header.check(Kind::Observation, Self::SIZE)?;
        let (w, h) = (self.frame_width as usize, self.frame_height as usize);
        if w == 0 || h == 0 || w > MAX_FRAME_WIDTH || h > MAX_FRAME_HEIGHT {
            return Err(LayoutError::Field(format!(
                "frame {w}×{h} outside 1..={MAX_FRAME_WIDTH}×{MAX_FRAME_HEIGHT}"
            )));
        }
        let n = self.instruction_len as usize;
        if n > MAX_INSTRUCTION_BYTES {
            return Err(LayoutError::Field(format!(
                "instruction of {n} bytes exceeds {MAX_INSTRUCTION_BYTES}"
            )));
        }
        let text = core::str::from_utf8(&self.instruction[..n])
            .map_err(|_| LayoutError::Field("instruction is not UTF-8".into()))?;
        Ok((&self.frame[..w * h * 3], text))
    }
}

impl ChunkMsg {
    /// Size of the message, bytes.
    pub const SIZE: usize = core::mem::size_of::<ChunkMsg>();

    /// Header set, every other field zero: the value of the chunk board before the first
    /// chunk (`published_ns == 0`), and the start of each chunk the daemon fills.
    pub fn empty() -> Self {
        ChunkMsg {
            header: Header::new(Kind::Chunk, Self::SIZE),
            error: 0,
            obs_seq: 0,
            obs_capture_ns: 0,
            received_ns: 0,
            published_ns: 0,
            stage_us: [0.0; STAGES],
            actions: [[0.0; JOINTS]; CHUNK_STEPS],
        }
    }
}

impl HealthMsg {
    /// Size of the message, bytes.
    pub const SIZE: usize = core::mem::size_of::<HealthMsg>();

    /// Header set, every other field zero (no tick yet).
    pub fn empty() -> Self {
        HealthMsg {
            header: Header::new(Kind::Health, Self::SIZE),
            state: 0,
            heartbeat: 0,
            now_ns: 0,
            steps: 0,
            deadline_misses: 0,
            bad_inputs: 0,
            last_stage_us: [0.0; STAGES],
        }
    }
}

/// `(field, offset, size)` of every field of each message, for the layout test against
/// the Python mirror.
pub fn layout_table() -> Vec<(&'static str, usize, usize)> {
    use core::mem::{offset_of, size_of};
    macro_rules! f {
        ($t:ty, $name:literal, $field:ident, $ft:ty) => {
            (
                concat!(stringify!($t), ".", $name),
                offset_of!($t, $field),
                size_of::<$ft>(),
            )
        };
    }
    vec![
        ("ObservationMsg", 0, ObservationMsg::SIZE),
        f!(ObservationMsg, "header", header, Header),
        f!(ObservationMsg, "frame_width", frame_width, u32),
        f!(ObservationMsg, "seq", seq, u64),
        f!(ObservationMsg, "capture_ns", capture_ns, u64),
        f!(ObservationMsg, "frame_height", frame_height, u32),
        f!(ObservationMsg, "instruction_len", instruction_len, u32),
        f!(ObservationMsg, "qpos", qpos, [f32; JOINTS]),
        f!(
            ObservationMsg,
            "instruction",
            instruction,
            [u8; MAX_INSTRUCTION_BYTES]
        ),
        f!(ObservationMsg, "frame", frame, [u8; MAX_FRAME_BYTES]),
        ("ChunkMsg", 0, ChunkMsg::SIZE),
        f!(ChunkMsg, "header", header, Header),
        f!(ChunkMsg, "error", error, u32),
        f!(ChunkMsg, "obs_seq", obs_seq, u64),
        f!(ChunkMsg, "obs_capture_ns", obs_capture_ns, u64),
        f!(ChunkMsg, "received_ns", received_ns, u64),
        f!(ChunkMsg, "published_ns", published_ns, u64),
        f!(ChunkMsg, "stage_us", stage_us, [f32; STAGES]),
        f!(ChunkMsg, "actions", actions, [[f32; JOINTS]; CHUNK_STEPS]),
        ("HealthMsg", 0, HealthMsg::SIZE),
        f!(HealthMsg, "header", header, Header),
        f!(HealthMsg, "state", state, u32),
        f!(HealthMsg, "heartbeat", heartbeat, u64),
        f!(HealthMsg, "now_ns", now_ns, u64),
        f!(HealthMsg, "steps", steps, u64),
        f!(HealthMsg, "deadline_misses", deadline_misses, u64),
        f!(HealthMsg, "bad_inputs", bad_inputs, u64),
        f!(HealthMsg, "last_stage_us", last_stage_us, [f32; STAGES]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headers_catch_other_layouts() {
        let h = Header::new(Kind::Chunk, ChunkMsg::SIZE);
        assert!(h.check(Kind::Chunk, ChunkMsg::SIZE).is_ok());
        assert!(h.check(Kind::Observation, ChunkMsg::SIZE).is_err());
        assert!(h.check(Kind::Chunk, ChunkMsg::SIZE + 8).is_err());
        let mut old = h;
        old.version = LAYOUT_VERSION + 1;
        assert!(old.check(Kind::Chunk, ChunkMsg::SIZE).is_err());
    }

    #[test]
    fn layout_table_is_consistent() {
        let t = layout_table();
        assert!(t.iter().all(|(_, off, size)| *size > 0 && *off < 1 << 21));
        assert_eq!(core::mem::size_of::<Header>(), 12);
    }
}
