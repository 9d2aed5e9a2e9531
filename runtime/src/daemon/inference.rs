//! The inference loop: the newest observation in, the policy on it, the chunk out.
//!
//! One [`InferenceLoop::cycle`] takes the newest observation (older ones are dropped
//! unprocessed), checks its layout and fields, re-tokenizes the instruction only when its
//! text changed, runs [`Policy::step`] straight into the chunk message's action array,
//! hands the chunk to the control loop and writes it to the chunk blackboard, then
//! notifies `chunk_ready`. After the first cycle with a given instruction a cycle
//! allocates nothing (`tests/tests/daemon_no_alloc.rs` counts).

use super::{DaemonError, Shared, error_code, ipc};
use crate::text::TextTokenizer;
use crate::vla::{Observation, Policy};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{blackboard, event, publish_subscribe};
use m2tok_client::msg::{CHUNK_STEPS, JOINTS, MAX_INSTRUCTION_BYTES};
use m2tok_client::{ChunkMsg, ENTRY_KEY, ObservationMsg, monotonic_ns};
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// What one cycle did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cycle {
    /// No new observation.
    Idle,
    /// A chunk was written for observation `obs_seq`; `error` is 0 or an
    /// [`error_code`].
    Served {
        /// The observation answered.
        obs_seq: u64,
        /// [`ChunkMsg::error`].
        error: u32,
    },
}

/// The services the loop's ports belong to: observations, the chunk board, the
/// chunk-ready and observation-ready events.
type Services = (
    publish_subscribe::PortFactory<ipc::Service, ObservationMsg, ()>,
    blackboard::PortFactory<ipc::Service, u64>,
    event::PortFactory<ipc::Service>,
    event::PortFactory<ipc::Service>,
);

/// The policy, the tokenizer and the daemon's observation and chunk ports.
pub struct InferenceLoop<'f> {
    policy: Policy<'f>,
    tokenizer: TextTokenizer,
    observations: Subscriber<ipc::Service, ObservationMsg, ()>,
    observation_ready: Listener<ipc::Service>,
    chunk: EntryHandleMut<ipc::Service, u64, ChunkMsg>,
    chunk_ready: Notifier<ipc::Service>,
    shared: Arc<Shared>,
    text_ids: Vec<u32>,
    last_text: [u8; MAX_INSTRUCTION_BYTES],
    last_len: usize,
    // Kept so the services live as long as the loop; declared last, dropped last.
    _writer: Writer<ipc::Service, u64>,
    _services: Services,
    _node: Node<ipc::Service>,
}

impl<'f> InferenceLoop<'f> {
    /// Creates the observation, chunk and chunk-ready services under `prefix` around a
    /// loaded policy. Fails if another daemon already serves the prefix, or if the
    /// policy's chunk is not the message's 8 × 14.
    pub fn open(
        prefix: &str,
        policy: Policy<'f>,
        tokenizer: TextTokenizer,
        shared: Arc<Shared>,
    ) -> Result<Self, DaemonError> {
        if policy.chunk_len() != CHUNK_STEPS * JOINTS {
            return Err(DaemonError::ChunkShape {
                got: policy.chunk_len(),
                want: CHUNK_STEPS * JOINTS,
            });
        }
        // Termination is the caller's flag: iceoryx2's own signal check (`Node::wait`)
        // allocates on every call.
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc)?;
        let names = m2tok_client::service_names(prefix);
        let name = |n: &str| -> Result<ServiceName, DaemonError> { n.try_into().map_err(ipc) };
        let obs_svc = node
            .service_builder(&name(&names.observation)?)
            .publish_subscribe::<ObservationMsg>()
            .subscriber_max_buffer_size(2)
            .open_or_create()
            .map_err(ipc)?;
        let board = node
            .service_builder(&name(&names.chunk)?)
            .blackboard_creator::<u64>()
            .max_readers(16)
            .add::<ChunkMsg>(ENTRY_KEY, ChunkMsg::empty())
            .create()
            .map_err(|e| DaemonError::PrefixTaken {
                prefix: prefix.to_string(),
                detail: format!("{e:?}"),
            })?;
        let event = |n: &str| {
            node.service_builder(&name(n)?)
                .event()
                .max_notifiers(32)
                .max_listeners(32)
                .open_or_create()
                .map_err(ipc)
        };
        let ready_svc = event(&names.chunk_ready)?;
        let obs_ready_svc = event(&names.observation_ready)?;
        let observation_ready = obs_ready_svc.listener_builder().create().map_err(ipc)?;
        let observations = obs_svc.subscriber_builder().create().map_err(ipc)?;
        let writer = board.writer_builder().create().map_err(ipc)?;
        let chunk = writer.entry::<ChunkMsg>(&ENTRY_KEY).map_err(ipc)?;
        let chunk_ready = ready_svc.notifier_builder().create().map_err(ipc)?;
        Ok(InferenceLoop {
            policy,
            tokenizer,
            observations,
            observation_ready,
            chunk,
            chunk_ready,
            shared,
            text_ids: Vec::with_capacity(1024),
            last_text: [0; MAX_INSTRUCTION_BYTES],
            last_len: usize::MAX,
            _writer: writer,
            _services: (obs_svc, board, ready_svc, obs_ready_svc),
            _node: node,
        })
    }

    /// Whether the policy runs its prefill-sized products on AMX.
    pub fn uses_amx(&self) -> bool {
        self.policy.uses_amx()
    }

    /// Waits up to `timeout` for a client's `observation_ready` event (returns at once if
    /// one came since the last wait); a cycle after it finds the observation.
    pub fn wait_for_observation(&self, timeout: std::time::Duration) {
        let _ = self.observation_ready.timed_wait(|_| {}, timeout);
    }

    /// Bytes of weights the policy packed as AMX tiles at load.
    pub fn packed_weight_bytes(&self) -> usize {
        self.policy.packed_weight_bytes()
    }

    /// Whether decode products run on int8 activations (VNNI).
    pub fn uses_int8(&self) -> bool {
        self.policy.uses_int8()
    }

    /// Serves the newest observation, if any (see the module doc).
    pub fn cycle(&mut self) -> Cycle {
        let mut newest = None;
        while let Ok(Some(sample)) = self.observations.receive() {
            newest = Some(sample);
        }
        let Some(sample) = newest else {
            return Cycle::Idle;
        };
        let mut out = ChunkMsg::empty();
        out.received_ns = monotonic_ns();
        let msg: &ObservationMsg = sample.payload();
        out.obs_seq = msg.seq;
        out.obs_capture_ns = msg.capture_ns;
        out.error = self.run_policy(msg, &mut out);
        let stats = &self.shared.stats;
        if out.error != 0 {
            stats.bad_inputs.fetch_add(1, Ordering::Relaxed);
        } else {
            stats.steps.fetch_add(1, Ordering::Relaxed);
        }
        drop(sample);
        out.published_ns = monotonic_ns();
        if out.error == 0
            && let Ok(mut h) = self.shared.handoff.lock()
        {
            h.actions = out.actions;
            h.obs_seq = out.obs_seq;
            h.capture_ns = out.obs_capture_ns;
            h.stage_us = out.stage_us;
            h.fresh = true;
        }
        self.chunk.update_with_copy(out);
        // A client that went away is not the daemon's failure.
        let _ = self.chunk_ready.notify();
        Cycle::Served {
            obs_seq: out.obs_seq,
            error: out.error,
        }
    }

    /// Checks the observation, tokenizes a changed instruction, runs the policy into
    /// `out.actions`; returns the error code (0: success).
    fn run_policy(&mut self, msg: &ObservationMsg, out: &mut ChunkMsg) -> u32 {
        let Ok((frame, text)) = msg.validate() else {
            return error_code::BAD_MESSAGE;
        };
        let tb = text.as_bytes();
        if tb.len() != self.last_len || tb != &self.last_text[..tb.len()] {
            // A new instruction: tokenized once, here, before any policy step uses it.
            match self.tokenizer.encode(text) {
                Ok(ids) => {
                    self.text_ids.clear();
                    self.text_ids.extend_from_slice(&ids);
                    self.last_text[..tb.len()].copy_from_slice(tb);
                    self.last_len = tb.len();
                }
                Err(_) => return error_code::BAD_TEXT,
            }
        }
        let obs = Observation {
            frame,
            qpos: &msg.qpos,
            text: &self.text_ids,
        };
        match self.policy.step(&obs, out.actions.as_flattened_mut()) {
            Ok(rep) => {
                let t = &rep.times;
                out.stage_us = [
                    t.preprocess_us as f32,
                    t.vision_us as f32,
                    t.projector_us as f32,
                    t.prefill_us as f32,
                    t.decode_total_us as f32,
                    t.m2tok_us as f32,
                    t.total_us as f32,
                ];
                0
            }
            Err(_) => {
                out.actions = [[0.0; JOINTS]; CHUNK_STEPS];
                error_code::BAD_INPUT
            }
        }
    }
}
