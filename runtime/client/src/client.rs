//! The robot-side API: connect to a running daemon's services, write observations in place
//! into loaned shared-memory samples, read the newest chunk or wait for one, read health.
//!
//! Observations go publish-subscribe (client → daemon). Chunks and health come back as
//! blackboard entries (daemon → clients): the daemon writes the newest value in place into
//! shared memory and every reader sees it, which is what a robot wants of a chunk (only the
//! newest one matters), and it is the one iceoryx2 0.10 sending path that allocates
//! nothing per message (a publisher's `loan` allocates its sample's shared state on the
//! heap). An event (`PREFIX/chunk_ready`) fires after each chunk, so waiting is blocking,
//! not polling.
//!
//! One client owns the robot at a time (the observation service has one publisher slot);
//! see [`crate::msg`] for the whole contract: service and type names, `seq` and
//! `session`, the frame-size rule, error codes and how a dead daemon is seen.

use crate::msg::{
    ChunkMsg, Header, HealthMsg, Kind, LayoutError, ObservationMsg, command, daemon_timeout_ns,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::reader::{EntryHandle, Reader};
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

/// The blackboard key of the chunk and of the health entry (each board holds one entry).
pub const ENTRY_KEY: u64 = 0;

/// The daemon's service names under a prefix (the daemon's config names the prefix).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceNames {
    /// Publish-subscribe of [`ObservationMsg`], clients → daemon.
    pub observation: String,
    /// Event a client notifies after each observation it sends (wakes the daemon).
    pub observation_ready: String,
    /// Blackboard with the newest [`ChunkMsg`] at [`ENTRY_KEY`].
    pub chunk: String,
    /// Event notified after every chunk written.
    pub chunk_ready: String,
    /// Blackboard with the newest [`HealthMsg`] at [`ENTRY_KEY`].
    pub health: String,
    /// Event service of commands ([`command`] ids: e-stop, reset).
    pub command: String,
}

/// The service names under `prefix`.
pub fn service_names(prefix: &str) -> ServiceNames {
    ServiceNames {
        observation: format!("{prefix}/observation"),
        observation_ready: format!("{prefix}/observation_ready"),
        chunk: format!("{prefix}/chunk"),
        chunk_ready: format!("{prefix}/chunk_ready"),
        health: format!("{prefix}/health"),
        command: format!("{prefix}/command"),
    }
}

/// What can go wrong on the client side.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No daemon serves these services (not started, or gone), or it serves them with
    /// other message types.
    #[error("no m2tok daemon serves {0:?}: is it running (with this layout)?")]
    DaemonAbsent(String),
    /// The shared-memory transport failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// Another client owns the robot (one observation source per robot).
    #[error(
        "another client already sends observations to {0:?}: one robot has one owner (stop it, or wait until it disconnects)"
    )]
    OwnerTaken(String),
    /// The daemon stopped writing health: it died or stalled.
    #[error(
        "the daemon's last heartbeat is {age_ms:.0} ms old (bound {bound_ms:.0} ms): it is gone or stalled"
    )]
    DaemonGone {
        /// Age of the last health record, ms.
        age_ms: f64,
        /// The bound it exceeded, ms.
        bound_ms: f64,
    },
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

/// The iceoryx2 ports of one connection; dropped as a whole when the daemon is gone, so
/// that a restarted daemon can make its services anew.
struct Ports {
    observations: Option<Publisher<ipc::Service, ObservationMsg, ()>>,
    observation_ready: Notifier<ipc::Service>,
    command: Notifier<ipc::Service>,
    chunk: EntryHandle<ipc::Service, u64, ChunkMsg>,
    chunk_ready: Listener<ipc::Service>,
    health: EntryHandle<ipc::Service, u64, HealthMsg>,
    // The ports above hold the readers' and the node's shared state; these keep the
    // readers themselves registered.
    _readers: (Reader<ipc::Service, u64>, Reader<ipc::Service, u64>),
    _node: Node<ipc::Service>,
}

/// A connection to the daemon: the robot's owner, or a reader only
/// ([`Client::connect_reader`]).
///
/// When the daemon's heartbeat stops (it died or stalled past [`daemon_timeout_ns`]),
/// calls fail with [`ClientError::DaemonGone`] and the connection lets go of the dead
/// daemon's services; later calls reconnect by themselves once a daemon serves the
/// prefix again (the same session goes on), so a restarted daemon serves clients that
/// stayed up.
pub struct Client {
    ports: Option<Ports>,
    prefix: String,
    owner: bool,
    latest: Option<ChunkMsg>,
    seq: u64,
    session: u64,
    last_attempt_ns: u64,
}

/// A non-zero id unique to this connection (process id and clock mixed by splitmix64).
fn new_session() -> u64 {
    let mut z = (std::process::id() as u64) << 32 ^ monotonic_ns();
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    (z ^ (z >> 31)).max(1)
}

/// Removes the shared-memory resources of nodes whose process died (a killed client's
/// publisher slot, a crashed daemon's ports), so the services keep working.
pub fn clean_dead_nodes() {
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

/// `CLOCK_MONOTONIC` now, ns (the clock every timestamp in the messages uses).
pub fn monotonic_ns() -> u64 {
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec.
    unsafe { clock_gettime(1, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}
unsafe extern "C" {
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

impl Client {
    /// Connects to the daemon serving `prefix` (e.g. `"m2tok"`) as the robot's owner;
    /// fails with [`ClientError::DaemonAbsent`] when no daemon has created the services
    /// and with [`ClientError::OwnerTaken`] when another live client owns the robot.
    pub fn connect(prefix: &str) -> Result<Self, ClientError> {
        Self::new(prefix, true)
    }

    /// Connects to read chunks and health, and to send commands (an e-stop button, a
    /// monitor), without owning the robot: [`Client::send_observation`] is refused.
    pub fn connect_reader(prefix: &str) -> Result<Self, ClientError> {
        Self::new(prefix, false)
    }

    fn new(prefix: &str, owner: bool) -> Result<Self, ClientError> {
        Ok(Client {
            ports: Some(Ports::open(prefix, owner)?),
            prefix: prefix.to_string(),
            owner,
            latest: None,
            seq: 0,
            session: new_session(),
            last_attempt_ns: 0,
        })
    }
}

impl Ports {
    fn open(prefix: &str, owner: bool) -> Result<Self, ClientError> {
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(ipc)?;
        let names = service_names(prefix);
        let name = |n: &str| -> Result<ServiceName, ClientError> {
            n.try_into()
                .map_err(|e| ClientError::Ipc(format!("service name {n:?}: {e:?}")))
        };
        let absent = |n: &str| ClientError::DaemonAbsent(n.to_string());
        let obs = node
            .service_builder(&name(&names.observation)?)
            .publish_subscribe::<ObservationMsg>()
            .open()
            .map_err(|_| absent(&names.observation))?;
        let board = |n: &str| {
            node.service_builder(&name(n)?)
                .blackboard_opener::<u64>()
                .open()
                .map_err(|_| absent(n))?
                .reader_builder()
                .create()
                .map_err(ipc)
        };
        let chunk_reader = board(&names.chunk)?;
        let health_reader = board(&names.health)?;
        let chunk = chunk_reader
            .entry::<ChunkMsg>(&ENTRY_KEY)
            .map_err(|_| absent(&names.chunk))?;
        let health = health_reader
            .entry::<HealthMsg>(&ENTRY_KEY)
            .map_err(|_| absent(&names.health))?;
        let event = |n: &str| {
            node.service_builder(&name(n)?)
                .event()
                .open()
                .map_err(|_| absent(n))
        };
        let chunk_ready = event(&names.chunk_ready)?
            .listener_builder()
            .create()
            .map_err(ipc)?;
        let observation_ready = event(&names.observation_ready)?
            .notifier_builder()
            .create()
            .map_err(ipc)?;
        let command = event(&names.command)?
            .notifier_builder()
            .create()
            .map_err(ipc)?;
        let observations = if owner {
            let publisher = || obs.publisher_builder().create();
            Some(match publisher() {
                Ok(p) => p,
                Err(_) => {
                    // The slot may be a dead client's: reclaim it once, then decide.
                    clean_dead_nodes();
                    publisher().map_err(|_| ClientError::OwnerTaken(prefix.to_string()))?
                }
            })
        } else {
            None
        };
        Ok(Ports {
            observations,
            observation_ready,
            command,
            chunk,
            chunk_ready,
            health,
            _readers: (chunk_reader, health_reader),
            _node: node,
        })
    }
}

impl Ports {
    /// The newest health record, or `None` before the daemon's first tick.
    fn health(&self) -> Result<Option<HealthMsg>, ClientError> {
        let h = *self.health.get();
        if h.heartbeat == 0 && h.now_ns == 0 {
            return Ok(None);
        }
        h.header.check(Kind::Health, HealthMsg::SIZE)?;
        Ok(Some(h))
    }

    /// `Err(DaemonGone)` if the newest health record is older than its bound.
    fn check_alive(&self) -> Result<Option<HealthMsg>, ClientError> {
        let Some(h) = self.health()? else {
            return Ok(None);
        };
        let age = monotonic_ns().saturating_sub(h.now_ns);
        let bound = daemon_timeout_ns(h.period_ns);
        if age > bound {
            return Err(ClientError::DaemonGone {
                age_ms: age as f64 / 1e6,
                bound_ms: bound as f64 / 1e6,
            });
        }
        Ok(Some(h))
    }

    fn command(&self, id: usize) -> Result<(), ClientError> {
        self.command
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(ipc)
    }
}

/// The shortest time between two reconnection attempts, ns.
const RECONNECT_EVERY_NS: u64 = 50_000_000;

impl Client {
    /// This connection's session id (chunks carry it back).
    pub fn session(&self) -> u64 {
        self.session
    }

    /// Asks the daemon to latch its e-stop (every arm gets its e-stop frame and holds).
    pub fn estop(&mut self) -> Result<(), ClientError> {
        self.ports()?.command(command::ESTOP)
    }

    /// Asks the daemon to clear its e-stop (an operator's decision).
    pub fn reset_estop(&mut self) -> Result<(), ClientError> {
        self.ports()?.command(command::RESET_ESTOP)
    }

    /// Loans a sample, lets `fill` write the observation in place (the header, sequence
    /// number, session and capture time are set here; `fill` sets frame size, joints,
    /// instruction and frame bytes), and publishes it. Returns its sequence number.
    pub fn send_observation(
        &mut self,
        fill: impl FnOnce(&mut ObservationMsg),
    ) -> Result<u64, ClientError> {
        let (seq, session) = (self.seq + 1, self.session);
        let ports = self.ports()?;
        let publisher = ports.observations.as_ref().ok_or_else(|| {
            ClientError::Ipc("a reader connection cannot send observations".into())
        })?;
        let mut sample = publisher.loan_uninit().map_err(ipc)?;
        // SAFETY: every field is plain data for which all-zero bytes are valid, so the
        // zeroed sample is initialised.
        let mut sample = unsafe {
            std::ptr::write_bytes(sample.payload_mut().as_mut_ptr(), 0, 1);
            sample.assume_init()
        };
        let msg = sample.payload_mut();
        msg.header = Header::new(Kind::Observation, ObservationMsg::SIZE);
        msg.seq = seq;
        msg.session = session;
        msg.capture_ns = monotonic_ns();
        fill(msg);
        msg.header = Header::new(Kind::Observation, ObservationMsg::SIZE);
        msg.seq = seq;
        msg.session = session;
        sample.send().map_err(ipc)?;
        // The sample is delivered; the event only wakes the daemon sooner than its poll.
        let _ = ports.observation_ready.notify();
        self.seq = seq;
        Ok(seq)
    }

    /// The newest chunk the daemon has written for this session (an owner's) or for any
    /// session (a reader's), or `None` before the first one.
    pub fn latest_chunk(&mut self) -> Result<Option<ChunkMsg>, ClientError> {
        let (owner, session) = (self.owner, self.session);
        let c = *self.ports()?.chunk.get();
        if c.published_ns == 0 {
            return Ok(self.latest);
        }
        c.header.check(Kind::Chunk, ChunkMsg::SIZE)?;
        if owner && c.session != session {
            return Ok(self.latest);
        }
        if self
            .latest
            .is_none_or(|l| c.session != l.session || c.obs_seq >= l.obs_seq)
        {
            self.latest = Some(c);
        }
        Ok(self.latest)
    }

    /// Waits until a chunk answering observation `seq` (or a later one) is written;
    /// fails early with [`ClientError::DaemonGone`] when the daemon's heartbeat stops.
    pub fn wait_chunk(&mut self, seq: u64, timeout: Duration) -> Result<ChunkMsg, ClientError> {
        let t = Instant::now();
        loop {
            if let Some(c) = self.latest_chunk()?
                && c.obs_seq >= seq
            {
                return Ok(c);
            }
            let left = timeout.saturating_sub(t.elapsed());
            if left.is_zero() {
                return Err(ClientError::Timeout { seq, timeout });
            }
            self.check_alive()?;
            // The cap bounds the wait should a notification be lost with a dying daemon.
            self.ports()?
                .chunk_ready
                .timed_wait(|_| {}, left.min(Duration::from_millis(10)))
                .map_err(ipc)?;
        }
    }

    /// Fails with [`ClientError::DaemonGone`] when the newest health record is older than
    /// [`daemon_timeout_ns`] of its control period (10 periods, at least 200 ms): the
    /// daemon died or stalled. The connection then lets go of the daemon's services and
    /// the next call tries to reconnect. Before the first record it succeeds.
    pub fn check_alive(&mut self) -> Result<(), ClientError> {
        self.health().map(|_| ())
    }

    /// The daemon's newest health record (state, heartbeat, counters, last stage times),
    /// or `None` before its control loop's first tick; [`ClientError::DaemonGone`] when it
    /// is too old (see [`Client::check_alive`]).
    pub fn health(&mut self) -> Result<Option<HealthMsg>, ClientError> {
        let r = self.ports()?.check_alive();
        if let Err(ClientError::DaemonGone { .. }) = r {
            // Holding a dead daemon's boards would keep a restarted one from making them.
            self.ports = None;
        }
        r
    }

    /// The ports, reconnecting first (at most every 50 ms) if the daemon was gone. A
    /// reconnection is kept only if a live daemon writes health there: a dead daemon's
    /// services linger while any client holds them.
    fn ports(&mut self) -> Result<&Ports, ClientError> {
        if self.ports.is_none() {
            let now = monotonic_ns();
            if now.saturating_sub(self.last_attempt_ns) < RECONNECT_EVERY_NS {
                return Err(ClientError::DaemonAbsent(self.prefix.clone()));
            }
            self.last_attempt_ns = now;
            let p = Ports::open(&self.prefix, self.owner)?;
            p.check_alive()?;
            self.ports = Some(p);
        }
        self.ports
            .as_ref()
            .ok_or_else(|| ClientError::DaemonAbsent(self.prefix.clone()))
    }
}
