//! The inference loop: the newest observation in, the policy on it, the chunk out.
//!
//! One [`InferenceLoop::cycle`] takes the newest observation (older ones are dropped
//! unprocessed and counted), checks its layout, fields and frame size, re-tokenizes the
//! instruction only when its text changed, checks its values, runs [`Policy::step`]
//! straight into the chunk message's action array, hands the chunk to the control loop
//! and writes it to the chunk blackboard, then notifies `chunk_ready`. An observation the
//! policy refuses is the client's bad input; a failure of the model on a valid
//! observation is a model fault (its own error code and health bit). After the first
//! cycle with a given instruction a cycle allocates nothing
//! (`tests/tests/daemon_no_alloc.rs` counts).

use super::config::DaemonConfig;
use super::services::{self, BoardWriter, daemon_node};
use super::watch::Notes;
use super::{DaemonError, Shared, error_code, ipc};
use crate::text::TextTokenizer;
use crate::vla::{Observation, Policy};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use m2tok_client::msg::{JOINTS, MAX_CHUNK_STEPS, MAX_INSTRUCTION_BYTES};
use m2tok_client::{ChunkMsg, ObservationMsg, monotonic_ns};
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

/// The services the loop's ports belong to: observations, the chunk-ready and
/// observation-ready events.
type Services = (
    publish_subscribe::PortFactory<ipc::Service, ObservationMsg, ()>,
    event::PortFactory<ipc::Service>,
    event::PortFactory<ipc::Service>,
);

/// The policy, the tokenizer and the daemon's observation and chunk ports.
pub struct InferenceLoop<'f> {
    policy: Policy<'f>,
    tokenizer: TextTokenizer,
    observations: Subscriber<ipc::Service, ObservationMsg, ()>,
    observation_ready: Listener<ipc::Service>,
    chunk: BoardWriter<ChunkMsg>,
    chunk_ready: Notifier<ipc::Service>,
    shared: Arc<Shared>,
    frame: (usize, usize),
    text_ids: Vec<u32>,
    last_text: [u8; MAX_INSTRUCTION_BYTES],
    last_len: usize,
    /// Control period, ns, and the capture time of the observation the last chunk
    /// answered: how much of that chunk the robot had played when the next observation
    /// was captured (the control loop enters a chunk at its capture tick), which a motion
    /// draft continues from.
    period_ns: u64,
    last_capture_ns: Option<u64>,
    // Kept so the services live as long as the loop; declared last, dropped last.
    _services: Services,
    _node: Node<ipc::Service>,
}

impl<'f> InferenceLoop<'f> {
    /// Creates (or, after a crashed daemon, reopens) the observation, chunk and event
    /// services under the config's prefix around a loaded policy. The observation service
    /// takes one publisher: one robot, one owner. Fails if another daemon serves the
    /// prefix, or if the policy's chunk is not whole steps of 14 joints, at most
    /// [`MAX_CHUNK_STEPS`] of them.
    pub fn open(
        cfg: &DaemonConfig,
        policy: Policy<'f>,
        tokenizer: TextTokenizer,
        shared: Arc<Shared>,
    ) -> Result<Self, DaemonError> {
        let values = policy.chunk_len();
        if values == 0 || !values.is_multiple_of(JOINTS) || values > MAX_CHUNK_STEPS * JOINTS {
            return Err(DaemonError::ChunkShape {
                got: values,
                want: MAX_CHUNK_STEPS * JOINTS,
            });
        }
        let prefix = &cfg.prefix;
        let node = daemon_node(prefix)?;
        let names = m2tok_client::service_names(prefix);
        let obs_name: ServiceName = names.observation.as_str().try_into().map_err(ipc)?;
        let obs_svc = node
            .service_builder(&obs_name)
            .publish_subscribe::<ObservationMsg>()
            .max_publishers(1)
            .subscriber_max_buffer_size(2)
            .open_or_create()
            .map_err(ipc)?;
        let chunk = services::board(&node, prefix, &names.chunk, ChunkMsg::empty())?;
        let ready_svc = services::event(&node, &names.chunk_ready)?;
        let obs_ready_svc = services::event(&node, &names.observation_ready)?;
        let observation_ready = obs_ready_svc.listener_builder().create().map_err(ipc)?;
        let observations = obs_svc.subscriber_builder().create().map_err(ipc)?;
        let chunk_ready = ready_svc.notifier_builder().create().map_err(ipc)?;
        Ok(InferenceLoop {
            policy,
            tokenizer,
            observations,
            observation_ready,
            chunk,
            chunk_ready,
            shared,
            frame: (cfg.frame_width, cfg.frame_height),
            text_ids: Vec::with_capacity(1024),
            last_text: [0; MAX_INSTRUCTION_BYTES],
            last_len: usize::MAX,
            period_ns: cfg.period_ns().max(1),
            last_capture_ns: None,
            _services: (obs_svc, ready_svc, obs_ready_svc),
            _node: node,
        })
    }

    /// Whether the policy runs its prefill-sized products on AMX.
    pub fn uses_amx(&self) -> bool {
        self.policy.uses_amx()
    }

    /// Whether products of BF16 weights run on AVX-512 BF16.
    pub fn uses_bf16_dot(&self) -> bool {
        self.policy.uses_bf16_dot()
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

    /// Whether decode products run on int8 activations.
    pub fn uses_int8(&self) -> bool {
        self.policy.uses_int8()
    }

    /// Serves the newest observation, if any (see the module doc).
    pub fn cycle(&mut self) -> Cycle {
        let mut newest = None;
        while let Ok(Some(sample)) = self.observations.receive() {
            if newest.replace(sample).is_some() {
                let dropped = &self.shared.stats.dropped_observations;
                dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        let Some(sample) = newest else {
            return Cycle::Idle;
        };
        let mut out = ChunkMsg::empty();
        out.received_ns = monotonic_ns();
        let msg: &ObservationMsg = sample.payload();
        out.obs_seq = msg.seq;
        out.session = msg.session;
        out.obs_capture_ns = msg.capture_ns;
        out.error = if self.shared.estop.load(Ordering::Relaxed) {
            error_code::ESTOPPED
        } else {
            self.run_policy(msg, &mut out)
        };
        let stats = &self.shared.stats;
        match out.error {
            error_code::NONE => {
                stats.steps.fetch_add(1, Ordering::Relaxed);
                self.shared.model_fault.store(false, Ordering::Relaxed);
            }
            error_code::ESTOPPED => {}
            error_code::MODEL_FAULT => self.shared.model_fault.store(true, Ordering::Relaxed),
            _ => {
                stats.bad_inputs.fetch_add(1, Ordering::Relaxed);
            }
        }
        drop(sample);
        out.published_ns = monotonic_ns();
        if out.error == 0
            && let Ok(mut h) = self.shared.handoff.lock()
        {
            // Only the chunk's rows: the rest of the 64-step array is never read.
            let n = (out.steps as usize).min(MAX_CHUNK_STEPS);
            h.actions[..n].copy_from_slice(&out.actions[..n]);
            h.steps = n;
            h.obs_seq = out.obs_seq;
            h.session = out.session;
            h.capture_ns = out.obs_capture_ns;
            h.stage_us = out.stage_us;
            h.fresh = true;
        }
        self.chunk.write(out);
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
        let notes = &self.shared.notes;
        let refuse = |code: u32, why: std::fmt::Arguments<'_>| {
            Notes::record(&notes.refusal, msg.seq, code, why);
            code
        };
        let (frame, text) = match msg.validate() {
            Ok(v) => v,
            Err(e) => return refuse(error_code::BAD_MESSAGE, format_args!("{e}")),
        };
        // The byte count alone would take a transposed or re-cut frame for a good one.
        if (msg.frame_width as usize, msg.frame_height as usize) != self.frame {
            return refuse(
                error_code::WRONG_FRAME_SIZE,
                format_args!(
                    "frame {}×{}, the daemon serves {}×{}",
                    msg.frame_width, msg.frame_height, self.frame.0, self.frame.1
                ),
            );
        }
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
                Err(e) => return refuse(error_code::BAD_TEXT, format_args!("instruction: {e}")),
            }
        }
        let obs = Observation {
            frame,
            qpos: &msg.qpos,
            text: &self.text_ids,
        };
        if let Err(e) = self.policy.check(&obs) {
            return refuse(error_code::BAD_INPUT, format_args!("{e}"));
        }
        let steps = self.policy.chunk_len() / JOINTS;
        let played = self.last_capture_ns.map_or(steps as u64, |prev| {
            msg.capture_ns
                .saturating_sub(prev)
                .saturating_add(self.period_ns / 2)
                / self.period_ns
        });
        self.policy
            .set_executed(usize::try_from(played).unwrap_or(usize::MAX));
        match self
            .policy
            .step(&obs, &mut out.actions.as_flattened_mut()[..steps * JOINTS])
        {
            Ok(rep) => {
                out.steps = steps as u32;
                self.last_capture_ns = Some(msg.capture_ns);
                let stats = &self.shared.stats;
                for (c, n) in [
                    (&stats.decode_passes, rep.times.decode_passes),
                    (&stats.drafted_tokens, rep.spec.drafted),
                    (&stats.accepted_tokens, rep.spec.accepted),
                ] {
                    c.fetch_add(n as u64, Ordering::Relaxed);
                }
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
            Err(e) => {
                Notes::record(
                    &notes.model,
                    msg.seq,
                    error_code::MODEL_FAULT,
                    format_args!("{e}"),
                );
                out.actions = [[0.0; JOINTS]; MAX_CHUNK_STEPS];
                error_code::MODEL_FAULT
            }
        }
    }
}
