//! The daemon's iceoryx2 side: its named nodes, the liveness check that keeps two daemons
//! off one prefix, and services that a restarted daemon reopens.
//!
//! A daemon that crashed leaves its services alive while clients hold them. So at start
//! the daemon removes dead nodes' resources (its predecessor's ports among them), refuses
//! the prefix only if a *live* daemon node serves it, and opens whichever of its boards
//! already exist instead of failing on them. Clients that stayed attached keep their
//! ports and are served by the new daemon.

use super::{DaemonError, ipc, ipc_msg};
use iceoryx2::node::NodeView;
use iceoryx2::port::writer::EntryHandleMutError;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::blackboard::BlackboardCreateError;
use iceoryx2::service::port_factory::{blackboard, event};
use m2tok_client::ENTRY_KEY;
use std::fmt::Debug;
use std::time::{Duration, Instant};

/// The node name every daemon node for `prefix` carries.
pub fn node_name(prefix: &str) -> String {
    format!("m2tokd:{prefix}")
}

/// A node of the daemon serving `prefix`; termination is the caller's flag, as
/// iceoryx2's own signal check (`Node::wait`) allocates on every call.
pub fn daemon_node(prefix: &str) -> Result<Node<ipc::Service>, DaemonError> {
    let name = NodeName::new(&node_name(prefix)).map_err(ipc)?;
    NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc)
}

/// Removes dead nodes' resources, then fails with [`DaemonError::PrefixTaken`] if a live
/// daemon node serves `prefix`.
pub fn claim_prefix(prefix: &str) -> Result<(), DaemonError> {
    m2tok_client::clean_dead_nodes();
    let want = node_name(prefix);
    let mut live = None;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = &state
            && let Some(d) = view.details()
            && d.name().as_str() == want
        {
            live = Some(format!("live node {:?}", view.id()));
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    match live {
        Some(detail) => Err(DaemonError::PrefixTaken {
            prefix: prefix.to_string(),
            detail,
        }),
        None => Ok(()),
    }
}

/// The daemon's writable entry of one blackboard (key [`ENTRY_KEY`]), with the ports
/// and the service it needs alive.
pub struct BoardWriter<T: Copy + ZeroCopySend + Debug + 'static> {
    entry: EntryHandleMut<ipc::Service, u64, T>,
    _writer: Writer<ipc::Service, u64>,
    _board: blackboard::PortFactory<ipc::Service, u64>,
}

impl<T: Copy + ZeroCopySend + Debug + 'static> BoardWriter<T> {
    /// Overwrites the entry in place (allocation-free).
    pub fn write(&self, value: T) {
        self.entry.update_with_copy(value);
    }
}

/// How long a restarted daemon waits for a dead daemon's clients to let go of its
/// boards.
pub const BOARD_RELEASE_WAIT: Duration = Duration::from_secs(10);

/// Creates the blackboard `name` with one entry of `initial`. Where a dead daemon's
/// board lingers because clients still hold it, its entry cannot get a new writer
/// (iceoryx2 0.10 does not release a dead writer's entry): the daemon lets go of it and
/// retries until those clients, which see the daemon gone within their heartbeat bound,
/// have let go too ([`BOARD_RELEASE_WAIT`] at most). A live writer on it means another
/// daemon ([`DaemonError::PrefixTaken`]).
pub fn board<T: Copy + ZeroCopySend + Debug + 'static>(
    node: &Node<ipc::Service>,
    prefix: &str,
    name: &str,
    initial: T,
) -> Result<BoardWriter<T>, DaemonError> {
    let sname: ServiceName = name.try_into().map_err(ipc)?;
    let t0 = Instant::now();
    let mut said = false;
    loop {
        let created = node
            .service_builder(&sname)
            .blackboard_creator::<u64>()
            .max_readers(16)
            .add::<T>(ENTRY_KEY, initial)
            .create();
        let board = match created {
            Ok(b) => b,
            Err(BlackboardCreateError::AlreadyExists) => {
                match node
                    .service_builder(&sname)
                    .blackboard_opener::<u64>()
                    .open()
                {
                    Ok(b) => b,
                    // Gone between the two calls: create it on the next round.
                    Err(_) => {
                        std::thread::sleep(Duration::from_millis(5));
                        continue;
                    }
                }
            }
            Err(e) => return Err(ipc_msg(format!("creating {name}: {e:?}"))),
        };
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| DaemonError::PrefixTaken {
                prefix: prefix.to_string(),
                detail: format!("{name} has a live writer ({e:?})"),
            })?;
        match writer.entry::<T>(&ENTRY_KEY) {
            Ok(entry) => {
                entry.update_with_copy(initial);
                if said {
                    log::info!(
                        target: "m2tokd",
                        "{name}: released after {:.1} s",
                        t0.elapsed().as_secs_f64()
                    );
                }
                return Ok(BoardWriter {
                    entry,
                    _writer: writer,
                    _board: board,
                });
            }
            Err(EntryHandleMutError::HandleAlreadyExists) => {
                drop((writer, board));
                if t0.elapsed() > BOARD_RELEASE_WAIT {
                    return Err(ipc_msg(format!(
                        "{name}: a dead daemon's board is still held by clients after {BOARD_RELEASE_WAIT:?}"
                    )));
                }
                if !said {
                    log::warn!(
                        target: "m2tokd",
                        "{name}: a dead daemon's board is held by its clients; waiting for them to let go"
                    );
                    said = true;
                }
                m2tok_client::clean_dead_nodes();
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                return Err(ipc_msg(format!("{name}: entry of another type? ({e:?})")));
            }
        }
    }
}

/// Opens or creates the event service `name`.
pub fn event(
    node: &Node<ipc::Service>,
    name: &str,
) -> Result<event::PortFactory<ipc::Service>, DaemonError> {
    node.service_builder(&name.try_into().map_err(ipc)?)
        .event()
        .max_notifiers(32)
        .max_listeners(32)
        .open_or_create()
        .map_err(ipc)
}
