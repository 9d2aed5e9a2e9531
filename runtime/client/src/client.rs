//! The robot-side API: connect to a running daemon's services, write observations in place
//! into loaned shared-memory samples, read the newest chunk or wait for one.

use crate::msg::{ChunkMsg, Header, Kind, LayoutError, ObservationMsg};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

/// Service names under a prefix (the daemon's config names the prefix).
pub fn service_names(prefix: &str) -> [String; 3] {
    [
        format!("{prefix}/observation"),
        format!("{prefix}/chunk"),
        format!("{prefix}/health"),
    ]
}

/// What can go wrong on the client side.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No daemon serves these services (not started, or gone).
    #[error("no m2tok daemon serves {0:?}: is it running?")]
    DaemonAbsent(String),
    /// The shared-memory transport failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// A received message has another layout.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// No chunk arrived in time.
    #[error("no chunk for observation {seq} within {timeout:?}")]
    Timeout {
        /// The observation waited for.
        seq: u64,
        /// How long.
        timeout: Duration,
    },
}

fn ipc(e: impl std::fmt::Debug) -> ClientError {
    ClientError::Ipc(format!("{e:?}"))
}

/// A connection to the daemon.
pub struct Client {
    _node: Node<ipc::Service>,
    observations: Publisher<ipc::Service, ObservationMsg, ()>,
    chunks: Subscriber<ipc::Service, ChunkMsg, ()>,
    latest: Option<ChunkMsg>,
    seq: u64,
}

/// `CLOCK_MONOTONIC` now, ns (the clock every timestamp in the messages uses).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc_timespec();
    // SAFETY: clock_gettime writes one timespec.
    unsafe { clock_gettime(1, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}
fn libc_timespec() -> Timespec {
    Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    }
}
unsafe extern "C" {
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

impl Client {
    /// Connects to the daemon serving `prefix` (e.g. `"m2tok"`); fails with
    /// [`ClientError::DaemonAbsent`] when no daemon has created the services.
    pub fn connect(prefix: &str) -> Result<Self, ClientError> {
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(ipc)?;
        let [obs_name, chunk_name, _] = service_names(prefix);
        let open = |name: &str| -> Result<ServiceName, ClientError> {
            name.try_into()
                .map_err(|e| ClientError::Ipc(format!("service name {name:?}: {e:?}")))
        };
        let obs = node
            .service_builder(&open(&obs_name)?)
            .publish_subscribe::<ObservationMsg>()
            .open()
            .map_err(|_| ClientError::DaemonAbsent(obs_name.clone()))?;
        let chunk = node
            .service_builder(&open(&chunk_name)?)
            .publish_subscribe::<ChunkMsg>()
            .open()
            .map_err(|_| ClientError::DaemonAbsent(chunk_name.clone()))?;
        Ok(Client {
            observations: obs.publisher_builder().create().map_err(ipc)?,
            chunks: chunk.subscriber_builder().create().map_err(ipc)?,
            _node: node,
            latest: None,
            seq: 0,
        })
    }

    /// Loans a sample, lets `fill` write the observation in place (the header, sequence
    /// number and capture time are set here; `fill` sets frame size, joints, instruction
    /// and frame bytes), and publishes it. Returns its sequence number.
    pub fn send_observation(
        &mut self,
        fill: impl FnOnce(&mut ObservationMsg),
    ) -> Result<u64, ClientError> {
        let mut sample = self.observations.loan_uninit().map_err(ipc)?;
        // SAFETY: every field is plain data for which all-zero bytes are valid, so the
        // zeroed sample is initialised.
        let mut sample = unsafe {
            std::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
            sample.assume_init()
        };
        self.seq += 1;
        let msg = sample.payload_mut();
        msg.header = Header::new(Kind::Observation, ObservationMsg::SIZE);
        msg.seq = self.seq;
        msg.capture_ns = monotonic_ns();
        fill(msg);
        msg.header = Header::new(Kind::Observation, ObservationMsg::SIZE);
        msg.seq = self.seq;
        sample.send().map_err(ipc)?;
        Ok(self.seq)
    }

    /// Drains received chunks and returns the newest one seen so far.
    pub fn latest_chunk(&mut self) -> Result<Option<ChunkMsg>, ClientError> {
        while let Some(s) = self.chunks.receive().map_err(ipc)? {
            let c = *s.payload();
            c.header.check(Kind::Chunk, ChunkMsg::SIZE)?;
            if self.latest.is_none_or(|l| c.obs_seq >= l.obs_seq) {
                self.latest = Some(c);
            }
        }
        Ok(self.latest)
    }

    /// Waits until a chunk answering observation `seq` (or a later one) arrives.
    pub fn wait_chunk(&mut self, seq: u64, timeout: Duration) -> Result<ChunkMsg, ClientError> {
        let t = Instant::now();
        loop {
            if let Some(c) = self.latest_chunk()?
                && c.obs_seq >= seq
            {
                return Ok(c);
            }
            if t.elapsed() > timeout {
                return Err(ClientError::Timeout { seq, timeout });
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}
