//! The control loop: one tick per control period plays the chunks, passes every target
//! through each arm's safety filter and CAN driver, takes e-stop commands and writes
//! health.
//!
//! Time is wall time. A tick plays the target of the control period it runs in: when
//! ticks were missed (the process stopped, the thread starved), their targets are skipped,
//! never replayed back to back, and a gap longer than `stall_ms` is a stall fault: the
//! playing chunk is dropped and the arms hold until a chunk whose observation was captured
//! after the stall arrives. The safety filter limits speed per second of wall time, so no
//! tick spacing adds up to a jump.
//!
//! [`ControlLoop::tick`] is the allocation-free body (`tests/tests/daemon_no_alloc.rs`
//! counts); [`ControlLoop::run`] sleeps to absolute deadlines on `CLOCK_MONOTONIC` and
//! records each tick's lateness in a ring sized at start.

use super::config::{ArmOutput, DaemonConfig};
use super::schedule::{ChunkPlayer, Offer};
use super::services::{self, BoardWriter, daemon_node};
use super::watch::Notes;
use super::{DaemonError, Shared, ipc, realtime};
use crate::robot::{HoldReason, PiperArm, RobotError, TickOutcome};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event;
use m2tok_client::msg::{JOINTS, MAX_CHUNK_STEPS, STAGES, command, fault, hold, state};
use m2tok_client::{HealthMsg, monotonic_ns};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Control-tick lateness samples kept (a ring), for the exit summary.
pub const LATENESS_RING: usize = 1 << 16;

/// What one tick did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickReport {
    /// The target played this tick (before each arm's safety filter).
    pub target: [f32; JOINTS],
    /// Whether the arms held instead of streaming it.
    pub holding: bool,
    /// Whether a fresh chunk was taken this tick.
    pub took_chunk: bool,
    /// The [`state`] written to health.
    pub state: u32,
    /// The [`hold`] bits written to health.
    pub hold_reasons: u32,
}

/// Upper bounds (µs, exclusive) of the lateness histogram's buckets; a last bucket holds
/// the rest. Roughly 1-2-5 steps from 10 µs to 50 ms.
pub const LATENESS_BUCKETS_US: [u32; 13] = [
    10, 20, 50, 100, 200, 500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000,
];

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
    /// Ticks per bucket of [`LATENESS_BUCKETS_US`] (below each bound, and the rest last).
    pub histogram: [u64; LATENESS_BUCKETS_US.len() + 1],
}

/// Counters of the control loop itself, for health.
#[derive(Clone, Copy, Debug, Default)]
struct Counters {
    dropped_chunks: u64,
    stalls: u64,
    skipped_ticks: u64,
}

/// The chunk player, the arms, the command listener and the health blackboard.
pub struct ControlLoop {
    player: ChunkPlayer,
    arms: Vec<Option<PiperArm>>,
    health: BoardWriter<HealthMsg>,
    commands: Listener<ipc::Service>,
    shared: Arc<Shared>,
    start_ns: u64,
    period_ns: u64,
    deadline_ns: u64,
    stale_ns: u64,
    stall_ns: u64,
    ticks: u64,
    last_tick_ns: u64,
    /// Set by a stall; cleared by a chunk captured after `stall_end_ns`.
    stalled: bool,
    stall_end_ns: u64,
    /// Set by a stale chunk; cleared by a fresh one.
    stale: bool,
    playing_capture_ns: u64,
    playing_session: u64,
    estop: bool,
    /// An arm's bus failed on the last tick: every arm holds (one arm of a bimanual task
    /// must not go on alone).
    bus_fault: bool,
    counters: Counters,
    last_stage: [f32; STAGES],
    hold_target: [f32; JOINTS],
    lateness_us: Vec<u32>,
    _command_service: event::PortFactory<ipc::Service>,
    _node: Node<ipc::Service>,
}

/// Opens one arm's CAN output, or `None` for a simulated arm.
fn open_arm(
    output: &ArmOutput,
    cfg: &DaemonConfig,
    i: usize,
) -> Result<Option<PiperArm>, DaemonError> {
    let limits = cfg.arms[i].limits;
    let mut arm = match output {
        ArmOutput::Simulated => return Ok(None),
        ArmOutput::Can(iface) => PiperArm::open(iface, limits, cfg.period_ns())?,
        ArmOutput::CanFd(fd) => {
            let sock = inherited_socket(*fd)?;
            PiperArm::on_socket(sock, &format!("fd{fd}"), limits, cfg.period_ns())?
        }
    };
    arm.set_feedback_timeout_ns((cfg.feedback_timeout_ms * 1e6) as u64);
    Ok(Some(arm))
}

/// Leaves the driver's error for the operator's log. An I/O error is shown by its kind and
/// OS code, not its `Display`, which allocates the OS's message.
fn note_bus_error(shared: &Shared, arm: usize, e: &RobotError) {
    let slot = &shared.notes.bus;
    match e {
        RobotError::Bus { iface, source } => Notes::record(
            slot,
            arm as u64,
            0,
            format_args!(
                "CAN bus {iface}: {:?} (os error {})",
                source.kind(),
                source.raw_os_error().unwrap_or(0)
            ),
        ),
        other => Notes::record(slot, arm as u64, 0, format_args!("{other}")),
    }
}

/// Takes ownership of an inherited descriptor after checking that it is a socket.
fn inherited_socket(fd: i32) -> Result<socketcan::CanSocket, DaemonError> {
    use std::os::fd::{FromRawFd, OwnedFd};
    // SAFETY: fstat writes one stat struct; a bad descriptor is reported, not UB.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::fstat(fd, &mut st) };
    if r != 0 || st.st_mode & libc::S_IFMT != libc::S_IFSOCK {
        return Err(DaemonError::Robot(RobotError::Config(format!(
            "can_fd {fd} is not an open socket"
        ))));
    }
    // SAFETY: the descriptor is open, is a socket, and the config hands it to the daemon;
    // nothing else in this process owns it.
    Ok(socketcan::CanSocket::from(unsafe {
        OwnedFd::from_raw_fd(fd)
    }))
}

impl ControlLoop {
    /// Opens and enables the configured arms, waits up to `feedback_timeout_ms` for each
    /// CAN arm's feedback (an arm without it is not commanded until it arrives, and this
    /// says so), and creates the health blackboard and the command listener; tick 0 is
    /// `start_ns` (`CLOCK_MONOTONIC`, ns). iceoryx2 ports stay on the thread that made
    /// them, so this runs on the control thread.
    pub fn open(
        cfg: &DaemonConfig,
        shared: Arc<Shared>,
        start_ns: u64,
    ) -> Result<Self, DaemonError> {
        let node = daemon_node(&cfg.prefix)?;
        let names = m2tok_client::service_names(&cfg.prefix);
        let initial = HealthMsg {
            state: state::HOLDING,
            hold_reasons: hold::NO_CHUNK,
            period_ns: cfg.period_ns(),
            ..HealthMsg::empty()
        };
        let health = services::board(&node, &cfg.prefix, &names.health, initial)?;
        let command_service = services::event(&node, &names.command)?;
        let commands = command_service.listener_builder().create().map_err(ipc)?;
        let mut arms = Vec::with_capacity(cfg.arms.len());
        for (i, a) in cfg.arms.iter().enumerate() {
            arms.push(open_arm(&a.output, cfg, i)?);
        }
        for arm in arms.iter_mut().flatten() {
            arm.enable(50)?;
        }
        let wait_ns = (cfg.feedback_timeout_ms * 1e6) as u64;
        let t0 = monotonic_ns();
        while arms.iter().flatten().any(|a| !a.feedback().complete())
            && monotonic_ns() - t0 < wait_ns
        {
            for arm in arms.iter_mut().flatten() {
                let _ = arm.poll_feedback(monotonic_ns());
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        for (i, (arm, a)) in arms.iter().zip(&cfg.arms).enumerate() {
            let side = if i == 0 { "left" } else { "right" };
            match arm {
                None => log::info!(target: "m2tokd", "arm {i} ({side}): {}", a.output),
                Some(arm) if arm.feedback().complete() => log::info!(
                    target: "m2tokd",
                    "arm {i} ({side}): {}, feedback received (joints {:?} rad); commands start from there",
                    a.output,
                    arm.feedback().joints
                ),
                Some(_) => log::warn!(
                    target: "m2tokd",
                    "arm {i} ({side}): {}: no feedback within {} ms; it is not commanded until its feedback arrives (health: hold reason NO_FEEDBACK)",
                    a.output, cfg.feedback_timeout_ms
                ),
            }
        }
        Ok(ControlLoop {
            player: ChunkPlayer::new(cfg.overlap.clone()),
            arms,
            health,
            commands,
            shared,
            start_ns,
            period_ns: cfg.period_ns(),
            deadline_ns: (cfg.deadline_ms * 1e6) as u64,
            stale_ns: (cfg.stale_ms * 1e6) as u64,
            stall_ns: (cfg.stall_ms * 1e6) as u64,
            ticks: 0,
            last_tick_ns: 0,
            stalled: false,
            stall_end_ns: 0,
            stale: false,
            playing_capture_ns: 0,
            playing_session: 0,
            estop: false,
            bus_fault: false,
            counters: Counters::default(),
            last_stage: [0.0; STAGES],
            hold_target: [0.0; JOINTS],
            lateness_us: vec![0; LATENESS_RING],
            _command_service: command_service,
            _node: node,
        })
    }

    /// Applies e-stop and reset commands that arrived since the last tick.
    fn take_commands(&mut self) {
        let (mut stop, mut reset) = (false, false);
        let _ = self.commands.try_wait(|a| match a.id.as_value() {
            command::ESTOP => stop = true,
            command::RESET_ESTOP => reset = true,
            _ => {}
        });
        // Both in one tick: stopping wins.
        if stop {
            self.estop = true;
            for arm in self.arms.iter_mut().flatten() {
                let _ = arm.estop();
            }
        } else if reset && self.estop {
            self.estop = false;
            for arm in self.arms.iter_mut().flatten() {
                let _ = arm.reset_estop();
            }
        }
        self.shared.estop.store(self.estop, Ordering::Relaxed);
    }

    /// Takes the inference loop's newest chunk, if any, at wall tick `now_ns`; returns
    /// whether one was taken to play.
    fn take_chunk(&mut self, now_ns: u64) -> bool {
        let stats = &self.shared.stats;
        let Ok(mut h) = self.shared.handoff.try_lock() else {
            return false;
        };
        if !h.fresh {
            return false;
        }
        h.fresh = false;
        self.last_stage = h.stage_us;
        if self.stalled && h.capture_ns <= self.stall_end_ns {
            // Observed before the stall ended: its timing is void.
            self.counters.dropped_chunks += 1;
            return false;
        }
        if now_ns.saturating_sub(h.capture_ns) > self.stale_ns {
            self.counters.dropped_chunks += 1;
            self.stale = true;
            return false;
        }
        if h.session != self.playing_session {
            // A new owner (or a restarted client): its seq starts again.
            self.player.clear();
            self.playing_session = h.session;
        }
        let capture_tick = h.capture_ns.saturating_sub(self.start_ns) / self.period_ns;
        let steps = h.steps.min(MAX_CHUNK_STEPS);
        match self
            .player
            .offer(&h.actions[..steps], h.obs_seq, capture_tick)
        {
            Offer::TooLate { .. } => {
                stats.deadline_misses.fetch_add(1, Ordering::Relaxed);
                stats.delays[MAX_CHUNK_STEPS].fetch_add(1, Ordering::Relaxed);
                false
            }
            Offer::Taken { delay } => {
                if let Some(n) = stats.delays.get(delay as usize) {
                    n.fetch_add(1, Ordering::Relaxed);
                }
                self.playing_capture_ns = h.capture_ns;
                self.stale = false;
                self.stalled = false;
                true
            }
            Offer::Older => {
                self.counters.dropped_chunks += 1;
                false
            }
        }
    }

    /// Runs one tick at `now_ns`: applies commands, detects a stall, moves to the wall
    /// tick (skipping missed ones), takes a fresh chunk if the inference loop left one,
    /// plays its target through every arm's safety filter, reads feedback, writes health.
    pub fn tick(&mut self, now_ns: u64) -> TickReport {
        self.take_commands();
        if self.last_tick_ns != 0 && now_ns.saturating_sub(self.last_tick_ns) > self.stall_ns {
            self.counters.stalls += 1;
            self.stalled = true;
            self.stall_end_ns = now_ns;
            self.player.clear();
        }
        self.last_tick_ns = now_ns;
        let wall_tick = now_ns.saturating_sub(self.start_ns) / self.period_ns;
        self.counters.skipped_ticks += self.player.seek(wall_tick);
        let took_chunk = self.take_chunk(now_ns);
        let played = self.player.play_at(wall_tick);
        if let Some(t) = played {
            self.hold_target = t;
        }
        let target = self.hold_target;
        let late = now_ns.saturating_sub(self.playing_capture_ns) > self.deadline_ns;
        let reason = if self.stalled {
            Some(HoldReason::Stall)
        } else if self.bus_fault {
            Some(HoldReason::Bus)
        } else if self.stale {
            Some(HoldReason::Stale)
        } else if played.is_none() {
            Some(HoldReason::NoChunk)
        } else if late {
            Some(HoldReason::Late)
        } else {
            None
        };
        let mut holds = reason.map_or(0, HoldReason::bit);
        if self.estop {
            holds |= hold::ESTOP;
        }
        let mut bus_fault = false;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            let Some(arm) = arm else { continue };
            if let Err(e @ RobotError::Bus { .. }) = arm.poll_feedback(now_ns) {
                note_bus_error(&self.shared, i, &e);
                bus_fault = true;
            }
            let mut t7 = [0.0f32; 7];
            t7.copy_from_slice(&target[i * 7..(i + 1) * 7]);
            match arm.tick(&t7, reason, now_ns) {
                Ok(TickOutcome::Hold(r)) => holds |= r.bit(),
                Ok(TickOutcome::Stream { .. }) => {}
                // A full transmit queue drops this tick's frames; the next tick sends
                // fresh targets.
                Err(RobotError::TxFull { .. }) => {}
                Err(e) => {
                    note_bus_error(&self.shared, i, &e);
                    bus_fault = true;
                }
            }
        }
        if bus_fault {
            holds |= hold::BUS;
        }
        self.bus_fault = bus_fault;
        let stats = &self.shared.stats;
        let faults = if self.stalled { fault::STALL } else { 0 }
            | if self.shared.model_fault.load(Ordering::Relaxed) {
                fault::MODEL
            } else {
                0
            }
            | if bus_fault { fault::BUS } else { 0 };
        let st = if self.estop {
            state::ESTOPPED
        } else if faults != 0 {
            state::FAULTED
        } else if holds != 0 {
            state::HOLDING
        } else {
            state::RUNNING
        };
        self.ticks += 1;
        self.shared.status.store(st, holds, faults);
        self.health.write(HealthMsg {
            state: st,
            heartbeat: self.ticks,
            now_ns,
            steps: stats.steps.load(Ordering::Relaxed),
            deadline_misses: stats.deadline_misses.load(Ordering::Relaxed),
            bad_inputs: stats.bad_inputs.load(Ordering::Relaxed),
            last_stage_us: self.last_stage,
            hold_reasons: holds,
            faults,
            dropped_observations: stats.dropped_observations.load(Ordering::Relaxed),
            dropped_chunks: self.counters.dropped_chunks,
            stalls: self.counters.stalls,
            skipped_ticks: self.counters.skipped_ticks,
            session: self.playing_session,
            period_ns: self.period_ns,
            decode_passes: stats.decode_passes.load(Ordering::Relaxed),
            drafted_tokens: stats.drafted_tokens.load(Ordering::Relaxed),
            accepted_tokens: stats.accepted_tokens.load(Ordering::Relaxed),
            ..HealthMsg::empty()
        });
        TickReport {
            target,
            holding: holds != 0,
            took_chunk,
            state: st,
            hold_reasons: holds,
        }
    }

    /// Ticks at the control rate until `done` is set: sleeps to the next wall tick's
    /// absolute deadline (in slices, so `done` is seen within 50 ms), records how late it
    /// woke, runs [`ControlLoop::tick`].
    pub fn run(&mut self, done: &AtomicBool) {
        while !done.load(Ordering::Relaxed) {
            // After a tick the player points at the next wall tick, so a late wake-up
            // never queues the ticks it missed.
            let due = self.start_ns + self.player.tick() * self.period_ns;
            let mut now = monotonic_ns();
            while now < due && !done.load(Ordering::Relaxed) {
                realtime::sleep_until_ns(due.min(now + 50_000_000));
                now = monotonic_ns();
            }
            if done.load(Ordering::Relaxed) {
                break;
            }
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
        let mut histogram = [0u64; LATENESS_BUCKETS_US.len() + 1];
        for &us in j.iter() {
            histogram[LATENESS_BUCKETS_US.partition_point(|&b| b <= us)] += 1;
        }
        Some(Lateness {
            ticks: self.ticks,
            p50_us: j[n / 2],
            p99_us: j[(n * 99) / 100],
            max_us: j[n - 1],
            histogram,
        })
    }

    /// Disables the arms (end of service).
    pub fn shutdown(&mut self) {
        for arm in self.arms.iter_mut().flatten() {
            let _ = arm.disable();
        }
    }
}
