//! Message layouts. Sizes are fixed at compile time (shared memory holds whole messages);
//! the camera frame has a maximum size and the observation says which part is used.
//!
//! The contract a client written from scratch needs (the Python mirror in
//! `tools/client/m2tok_client.py` follows it and `tools/client/test_client.py` checks it):
//!
//! | service (under the config's prefix) | iceoryx2 pattern | payload type name | who writes |
//! |---|---|---|---|
//! | `PREFIX/observation` | publish-subscribe, **one publisher** (the owner) | `M2TokObservation` ([`ObservationMsg`]) | the robot's client |
//! | `PREFIX/observation_ready` | event | — | the client, after each observation |
//! | `PREFIX/chunk` | blackboard, key type `u64`, one entry at key 0 | `M2TokChunk` ([`ChunkMsg`]) | the daemon |
//! | `PREFIX/chunk_ready` | event | — | the daemon, after each chunk |
//! | `PREFIX/health` | blackboard, key type `u64`, one entry at key 0 | `M2TokHealth` ([`HealthMsg`]) | the daemon, every control tick |
//! | `PREFIX/command` | event, ids in [`command`] | — | any process (e-stop, reset) |
//!
//! - **One owner.** The observation service takes one publisher: the client that connects
//!   first owns the robot until it disconnects or dies (its slot is reclaimed when the
//!   daemon's housekeeping, or the next client's connect, finds it dead). A second client
//!   is refused (`ClientError::OwnerTaken`); readers of chunks and health are not limited
//!   by ownership (16 readers per board).
//! - **`seq` and `session`.** `seq` counts a client's observations from 1; `session` is
//!   a non-zero id the client draws at connect. A chunk answers `(session, obs_seq)`; the
//!   daemon orders chunks by `seq` within a session and a new session replaces the old
//!   one's chunks, so a restarted client starts again from `seq` 1.
//! - **Frame size.** `frame_width × frame_height` must equal the daemon's configured frame
//!   size (each at most 640 × 480); the first `frame_width · frame_height · 3` bytes of
//!   `frame` are the RGB image, row-major. Another size is refused with
//!   [`error::WRONG_FRAME_SIZE`], whatever its byte count.
//! - **Liveness.** The daemon writes health every control tick; a health record whose
//!   `now_ns` is older than [`daemon_timeout_ns`] of its `period_ns` means the daemon is
//!   gone or stalled.

use iceoryx2::prelude::ZeroCopySend;

/// `"M2TK"` little-endian: every message's first four bytes.
pub const MAGIC: u32 = u32::from_le_bytes(*b"M2TK");
/// Bumped whenever a layout below changes.
pub const LAYOUT_VERSION: u16 = 4;
/// Joint values per observation and per action step (2 arms × (6 joints + gripper)).
pub const JOINTS: usize = 14;
/// Most action steps one chunk carries (1.28 s at 50 Hz); a chunk's own count is
/// [`ChunkMsg::steps`], the model's chunk length (SPEC's M²Tok has 8; a tokenizer trained
/// on longer chunks gives fewer, longer answers).
pub const MAX_CHUNK_STEPS: usize = 64;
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

/// [`ChunkMsg::error`] codes: 0 is a valid chunk, anything else means its actions are not
/// to be played.
pub mod error {
    /// The chunk is valid.
    pub const NONE: u32 = 0;
    /// The observation's layout or fields were invalid (header, sizes, UTF-8).
    pub const BAD_MESSAGE: u32 = 1;
    /// The policy refused the observation's values (NaN or out-of-range joints).
    pub const BAD_INPUT: u32 = 2;
    /// The instruction could not be tokenized.
    pub const BAD_TEXT: u32 = 3;
    /// The frame's width × height is not the daemon's configured frame size.
    pub const WRONG_FRAME_SIZE: u32 = 4;
    /// The model failed on a valid observation (a fault of the daemon, not the client's
    /// input); health shows [`super::fault::MODEL`].
    pub const MODEL_FAULT: u32 = 5;
    /// The e-stop is latched: no actions until it is reset.
    pub const ESTOPPED: u32 = 6;
}

/// [`HealthMsg::state`] values, most severe first in precedence.
pub mod state {
    /// Streaming the policy's targets to every commanded arm.
    pub const RUNNING: u32 = 0;
    /// Holding the last safe target; [`HealthMsg::hold_reasons`](super::HealthMsg) says why.
    pub const HOLDING: u32 = 1;
    /// The e-stop is latched (a client's request or an operator's): nothing moves until
    /// it is reset.
    pub const ESTOPPED: u32 = 2;
    /// A fault is active ([`HealthMsg::faults`](super::HealthMsg)); the arms hold.
    pub const FAULTED: u32 = 3;
}

/// Bits of [`HealthMsg::hold_reasons`]: why the last tick held instead of streaming.
pub mod hold {
    /// No chunk to play: none arrived yet, or the playing one ran out.
    pub const NO_CHUNK: u32 = 1 << 0;
    /// A target was NaN or infinite.
    pub const NON_FINITE: u32 = 1 << 1;
    /// The playing chunk's observation is older than `deadline_ms`.
    pub const LATE: u32 = 1 << 2;
    /// The newest chunk's observation was older than `stale_ms` when it arrived (dropped).
    pub const STALE: u32 = 1 << 3;
    /// An arm's measured position is unknown (no feedback yet, or it stopped).
    pub const NO_FEEDBACK: u32 = 1 << 4;
    /// The control loop stalled past `stall_ms`; holding until a chunk observed after it.
    pub const STALL: u32 = 1 << 5;
    /// An arm's CAN bus failed.
    pub const BUS: u32 = 1 << 6;
    /// The e-stop is latched.
    pub const ESTOP: u32 = 1 << 7;
}

/// Bits of [`HealthMsg::faults`]: conditions that put the daemon in [`state::FAULTED`].
pub mod fault {
    /// The control loop stalled past `stall_ms` (cleared by a chunk observed after it).
    pub const STALL: u32 = 1 << 0;
    /// The model failed on a valid observation (cleared by the next good step).
    pub const MODEL: u32 = 1 << 1;
    /// An arm's CAN bus failed (cleared when the bus takes frames again).
    pub const BUS: u32 = 1 << 2;
}

/// Event ids on the `PREFIX/command` event service.
pub mod command {
    /// Latch the e-stop: every arm gets its e-stop frame and holds; chunks carry
    /// [`super::error::ESTOPPED`].
    pub const ESTOP: usize = 1;
    /// Clear the e-stop (an operator's decision); arms resume from where they are.
    pub const RESET_ESTOP: usize = 2;
}

/// How old a health record may be before the daemon is taken for gone: 10 control
/// periods, at least 200 ms (ns).
pub const fn daemon_timeout_ns(period_ns: u64) -> u64 {
    let t = period_ns.saturating_mul(10);
    if t < 200_000_000 { 200_000_000 } else { t }
}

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
    /// Sequence number, from 1, increasing per session.
    pub seq: u64,
    /// Capture time, ns on `CLOCK_MONOTONIC`.
    pub capture_ns: u64,
    /// The client's session id (non-zero, drawn at connect).
    pub session: u64,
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
    /// An [`error`] code: non-zero means the chunk is not valid.
    pub error: u32,
    /// Sequence number of the observation it answers.
    pub obs_seq: u64,
    /// Capture time of that observation, ns (`CLOCK_MONOTONIC`).
    pub obs_capture_ns: u64,
    /// When the daemon received it, ns.
    pub received_ns: u64,
    /// When the chunk was published, ns.
    pub published_ns: u64,
    /// The session of the observation it answers.
    pub session: u64,
    /// Per-stage time, µs (see [`STAGES`]).
    pub stage_us: [f32; STAGES],
    /// Action steps in `actions` (the model's chunk length, at most [`MAX_CHUNK_STEPS`]);
    /// the rows after them are zero.
    pub steps: u32,
    /// Absolute joint targets, `[step][joint]`; the first `steps` rows are the chunk.
    pub actions: [[f32; JOINTS]; MAX_CHUNK_STEPS],
}

/// Daemon health, written every control tick.
#[repr(C)]
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("M2TokHealth")]
pub struct HealthMsg {
    /// Layout check.
    pub header: Header,
    /// A [`state`] value.
    pub state: u32,
    /// Control ticks run (a missed tick is skipped, not run).
    pub heartbeat: u64,
    /// Publication time, ns (`CLOCK_MONOTONIC`).
    pub now_ns: u64,
    /// Policy steps run.
    pub steps: u64,
    /// Chunks that arrived with every action in the past, or whose observation is older
    /// than the deadline.
    pub deadline_misses: u64,
    /// Observations refused (any non-zero chunk error but [`error::ESTOPPED`]).
    pub bad_inputs: u64,
    /// Last step's stage times, µs.
    pub last_stage_us: [f32; STAGES],
    /// [`hold`] bits of the last tick (0 while running).
    pub hold_reasons: u32,
    /// Active [`fault`] bits.
    pub faults: u32,
    /// Observations never served because a newer one arrived first.
    pub dropped_observations: u64,
    /// Chunks the control loop dropped: stale, older than the one playing, or from before
    /// a stall.
    pub dropped_chunks: u64,
    /// Control-loop stalls past `stall_ms`.
    pub stalls: u64,
    /// Control ticks skipped because their time had passed (not replayed).
    pub skipped_ticks: u64,
    /// The session whose chunks are playing (0: none yet).
    pub session: u64,
    /// The control period, ns.
    pub period_ns: u64,
    /// LM decode passes over all policy steps (a plain step makes one per answer token
    /// after the first; speculative verify passes decide several).
    pub decode_passes: u64,
    /// Draft tokens fed to speculative verify passes, over all steps.
    pub drafted_tokens: u64,
    /// Of those, the ones equal to greedy decoding's choice (accepted).
    pub accepted_tokens: u64,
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
            session: 0,
            stage_us: [0.0; STAGES],
            steps: 0,
            actions: [[0.0; JOINTS]; MAX_CHUNK_STEPS],
        }
    }

    /// The chunk's targets: the first [`ChunkMsg::steps`] rows of `actions` (a count over
    /// [`MAX_CHUNK_STEPS`] from a broken writer is cut there).
    pub fn chunk(&self) -> &[[f32; JOINTS]] {
        let n = (self.steps as usize).min(MAX_CHUNK_STEPS);
        &self.actions[..n]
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
            hold_reasons: 0,
            faults: 0,
            dropped_observations: 0,
            dropped_chunks: 0,
            stalls: 0,
            skipped_ticks: 0,
            session: 0,
            period_ns: 0,
            decode_passes: 0,
            drafted_tokens: 0,
            accepted_tokens: 0,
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
        f!(ObservationMsg, "session", session, u64),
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
        f!(ChunkMsg, "session", session, u64),
        f!(ChunkMsg, "stage_us", stage_us, [f32; STAGES]),
        f!(ChunkMsg, "steps", steps, u32),
        f!(
            ChunkMsg,
            "actions",
            actions,
            [[f32; JOINTS]; MAX_CHUNK_STEPS]
        ),
        ("HealthMsg", 0, HealthMsg::SIZE),
        f!(HealthMsg, "header", header, Header),
        f!(HealthMsg, "state", state, u32),
        f!(HealthMsg, "heartbeat", heartbeat, u64),
        f!(HealthMsg, "now_ns", now_ns, u64),
        f!(HealthMsg, "steps", steps, u64),
        f!(HealthMsg, "deadline_misses", deadline_misses, u64),
        f!(HealthMsg, "bad_inputs", bad_inputs, u64),
        f!(HealthMsg, "last_stage_us", last_stage_us, [f32; STAGES]),
        f!(HealthMsg, "hold_reasons", hold_reasons, u32),
        f!(HealthMsg, "faults", faults, u32),
        f!(HealthMsg, "dropped_observations", dropped_observations, u64),
        f!(HealthMsg, "dropped_chunks", dropped_chunks, u64),
        f!(HealthMsg, "stalls", stalls, u64),
        f!(HealthMsg, "skipped_ticks", skipped_ticks, u64),
        f!(HealthMsg, "session", session, u64),
        f!(HealthMsg, "period_ns", period_ns, u64),
        f!(HealthMsg, "decode_passes", decode_passes, u64),
        f!(HealthMsg, "drafted_tokens", drafted_tokens, u64),
        f!(HealthMsg, "accepted_tokens", accepted_tokens, u64),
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
