//! The messages robot processes and the policy daemon exchange, as `#[repr(C)]` types with
//! a fixed layout (mirrored field for field by the Python client in `tools/client`), and
//! the checks that catch a peer built with another layout.
//!
//! Every message starts with a [`Header`]: a magic number, the layout version, the
//! message kind and its size in bytes, so a receiver refuses a message whose layout
//! differs instead of misreading it.

#![warn(missing_docs)]

pub mod client;
pub mod codes;
pub mod msg;

pub use client::{
    Client, ClientError, ENTRY_KEY, ServiceNames, clean_dead_nodes, monotonic_ns, service_names,
};
pub use msg::{ChunkMsg, Header, HealthMsg, Kind, LayoutError, ObservationMsg};
