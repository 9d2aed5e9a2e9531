//! The control loop: one tick per control period plays the chunks, passes every target
//! through each arm's safety filter and CAN driver, and writes health.
//!
//! [`ControlLoop::tick`] is the allocation-free body (`tests/tests/daemon_no_alloc.rs`
//! counts); [`ControlLoop::run`] sleeps to absolute deadlines on `CLOCK_MONOTONIC` and
//! records each tick's lateness in a ring sized at start.

use super::config::DaemonConfig;
use super::schedule::{ChunkPlayer, Offer};
use super::{DaemonError, Shared, ipc, realtime};
use crate::robot::{PiperArm, TickOutcome};
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::blackboard;
use m2tok_client::msg::{CHUNK_STEPS, JOINTS, STAGES};
use m2tok_client::{ENTRY_KEY, HealthMsg};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Control-tick lateness samples kept (a ring), for the exit summary.
pub const LATENESS_RING: usize = 1 << 16;

/// [`HealthMsg::state`] values.
pub mod state {
    /// Streaming the policy's targets.
    pub const RUNNING: u32 = 0;
    /// Holding the last safe target (late, stale, bad value or a bus error).
    pub const HOLDING: u32 = 1;
}

/// What one tick did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickReport {
    /// The target played this tick (before each arm's safety filter).
    pub target: [f32; JOINTS],
    /// Whether the arms held instead of streaming it.
    pub holding: bool,
    /// Whether a fresh chunk was taken this tick.
    pub took_chunk: bool,
}

/// Lateness of the control ticks, µs after their deadline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lateness {
    /// Ticks run.
    pub ticks: u64,
    /// Median, µs.
    pub p50_us: u32,
    /// 99th percentile, µs.
    pub p99_us: u32,
    /// Worst, µs.
    pub max_us: u32,
}

fn health_msg() -> HealthMsg {
    HealthMsg {
        state: state::HOLDING,
        ..HealthMsg::empty()
    }
}

/// The chunk player, the arms and the health blackboard.
pub struct ControlLoop {
    player: ChunkPlayer,
    arms: Vec<Option<PiperArm>>,
    health: EntryHandleMut<ipc::Service, u64, HealthMsg>,
    shared: Arc<Shared>,
    start_ns: u64,
    period_ns: u64,
    deadline_ns: u64,
    stale_ns: u64,
    ticks: u64,
    last_stage: [f32; STAGES],
    last_chunk_ns: u64,
    hold_target: [f32; JOINTS],
    lateness_us: Vec<u32>,
    _writer: Writer<ipc::Service, u64>,
    _board: blackboard::PortFactory<ipc::Service, u64>,
    _node: Node<ipc::Service>,
}

impl ControlLoop {
    /// Opens and enables the configured arms and creates the health blackboard; tick 0 is
    /// `start_ns` (`CLOCK_MONOTONIC`, ns). iceoryx2 ports stay on the thread that made
    /// them, so this runs on the control thread.
    pub fn open(
        cfg: &DaemonConfig,
        shared: Arc<Shared>,
        start_ns: u64,
    ) -> Result<Self, DaemonError> {
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc)?;
        let name = m2tok_client::service_names(&cfg.prefix).health;
        let board = node
            .service_builder(&name.as_str().try_into().map_err(ipc)?)
            .blackboard_creator::<u64>()
            .max_readers(16)
            .add::<HealthMsg>(ENTRY_KEY, health_msg())
            .create()
            .map_err(|e| DaemonError::PrefixTaken {
                prefix: cfg.prefix.clone(),
                detail: format!("{e:?}"),
            })?;
        let writer = board.writer_builder().create().map_err(ipc)?;
        let health = writer.entry::<HealthMsg>(&ENTRY_KEY).map_err(ipc)?;
        let mut arms = Vec::with_capacity(cfg.arms.len());
        for a in &cfg.arms {
            arms.push(match &a.iface {
                Some(iface) => Some(PiperArm::open(iface, a.limits)?),
                None => None,
            });
        }
        for arm in arms.iter_mut().flatten() {
            arm.enable(50)?;
        }
        Ok(ControlLoop {
            player: ChunkPlayer::new(cfg.overlap.clone()),
            arms,
            health,
            shared,
            start_ns,
            period_ns: (1e9 / cfg.control_hz) as u64,
            deadline_ns: (cfg.deadline_ms * 1e6) as u64,
            stale_ns: (cfg.stale_ms * 1e6) as u64,
            ticks: 0,
            last_stage: [0.0; STAGES],
            last_chunk_ns: 0,
            hold_target: [0.0; JOINTS],
            lateness_us: vec![0; LATENESS_RING],
            _writer: writer,
            _board: board,
            _node: node,
        })
    }

    /// Runs one tick at `now_ns`: takes a fresh chunk if the inference loop left one,
    /// plays the next target (holding when inference is late, the observation stale, or
    /// an arm refuses it), streams it to the arms, reads their feedback, writes health.
    pub fn tick(&mut self, now_ns: u64) -> TickReport {
        let stats = &self.shared.stats;
        let mut stale = false;
        let mut took_chunk = false;
        if let Ok(mut h) = self.shared.handoff.try_lock()
            && h.fresh
        {
            h.fresh = false;
            took_chunk = true;
            let capture_tick = h.capture_ns.saturating_sub(self.start_ns) / self.period_ns;
            stale = now_ns.saturating_sub(h.capture_ns) > self.stale_ns;
            self.last_stage = h.stage_us;
            self.last_chunk_ns = now_ns;
            match self.player.offer(&h.actions, h.obs_seq, capture_tick) {
                Offer::TooLate { .. } => {
                    stats.deadline_misses.fetch_add(1, Ordering::Relaxed);
                    stats.delays[CHUNK_STEPS].fetch_add(1, Ordering::Relaxed);
                }
                Offer::Taken { delay } => {
                    if let Some(n) = stats.delays.get(delay as usize) {
                        n.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Offer::Older => {}
            }
        }
        let late =
            self.last_chunk_ns == 0 || now_ns.saturating_sub(self.last_chunk_ns) > self.deadline_ns;
        let target = match self.player.advance() {
            Some(t) => {
                self.hold_target = t;
                t
            }
            None => self.hold_target,
        };
        let mut holding = late || stale;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            let Some(arm) = arm else { continue };
            let mut t7 = [0.0f32; 7];
            t7.copy_from_slice(&target[i * 7..(i + 1) * 7]);
            match arm.tick(&t7, late, stale) {
                Ok(TickOutcome::Hold(_)) => holding = true,
                Ok(_) => {}
                Err(_) => holding = true, // bus gone: the arm keeps its last target
            }
            let _ = arm.poll_feedback();
        }
        self.ticks += 1;
        self.health.update_with_copy(HealthMsg {
            state: if holding {
                state::HOLDING
            } else {
                state::RUNNING
            },
            heartbeat: self.ticks,
            now_ns,
            steps: stats.steps.load(Ordering::Relaxed),
            deadline_misses: stats.deadline_misses.load(Ordering::Relaxed),
            bad_inputs: stats.bad_inputs.load(Ordering::Relaxed),
            last_stage_us: self.last_stage,
            ..health_msg()
        });
        TickReport {
            target,
            holding,
            took_chunk,
        }
    }

    /// Ticks at the control rate until `done` is set: sleeps to each tick's absolute
    /// deadline, records how late it woke, runs [`ControlLoop::tick`].
    pub fn run(&mut self, done: &AtomicBool) {
        while !done.load(Ordering::Relaxed) {
            let due = self.start_ns + self.ticks * self.period_ns;
            realtime::sleep_until_ns(due);
            let now = m2tok_client::monotonic_ns();
            let late_us = (now.saturating_sub(due) / 1000).min(u32::MAX as u64) as u32;
            self.lateness_us[(self.ticks as usize) % LATENESS_RING] = late_us;
            self.tick(now);
        }
    }

    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Lateness percentiles over the last [`LATENESS_RING`] ticks of [`ControlLoop::run`]
    /// (sorts the ring: call it once, at the end).
    pub fn lateness(&mut self) -> Option<Lateness> {
        let n = (self.ticks as usize).min(LATENESS_RING);
        if n == 0 {
            return None;
        }
        let j = &mut self.lateness_us[..n];
        j.sort_unstable();
        Some(Lateness {
            ticks: self.ticks,
            p50_us: j[n / 2],
            p99_us: j[(n * 99) / 100],
            max_us: j[n - 1],
        })
    }

    /// Disables the arms (end of service).
    pub fn shutdown(&mut self) {
        for arm in self.arms.iter_mut().flatten() {
            let _ = arm.disable();
        }
    }
}
