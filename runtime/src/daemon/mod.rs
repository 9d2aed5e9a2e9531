//! The policy daemon `m2tokd`: observations in over iceoryx2, the policy on the newest one,
//! chunks out over iceoryx2 and to the arms at the control rate, health published.
//!
//! Two loops on two threads. The inference loop takes the newest observation, checks it,
//! re-tokenizes the instruction only when its text changed, runs [`Policy::step`] and
//! publishes the chunk (written in place into a loaned sample). The control loop ticks at
//! `control_hz`, plays chunks through the [`ChunkPlayer`], passes every target through
//! each arm's safety filter and streams it, and publishes health. Neither allocates after
//! start-up (re-tokenizing a new instruction aside); a refused observation gets a chunk
//! with its error flag set, and the daemon goes on serving.

pub mod config;
pub mod schedule;

use crate::robot::{PiperArm, TickOutcome};
use crate::text::TextTokenizer;
use crate::vla::{Observation, Policy, PolicyOptions};
use config::DaemonConfig;
use iceoryx2::prelude::*;
use m2tok_client::msg::{CHUNK_STEPS, JOINTS, STAGES};
use m2tok_client::{
    ChunkMsg, Header, HealthMsg, Kind, ObservationMsg, monotonic_ns, service_names,
};
use schedule::{ChunkPlayer, Offer};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Error codes in [`ChunkMsg::error`].
pub mod error_code {
    /// The observation's layout or fields were invalid.
    pub const BAD_MESSAGE: u32 = 1;
    /// The policy refused the observation (NaN, out of range, wrong frame size, …).
    pub const BAD_INPUT: u32 = 2;
    /// The instruction could not be tokenized.
    pub const BAD_TEXT: u32 = 3;
}

/// The newest chunk, handed from the inference loop to the control loop.
#[derive(Clone, Copy)]
struct Handoff {
    actions: [[f32; JOINTS]; CHUNK_STEPS],
    obs_seq: u64,
    capture_ns: u64,
    stage_us: [f32; STAGES],
    fresh: bool,
}

/// Counters both loops update, read for health.
#[derive(Default)]
struct Stats {
    steps: AtomicU64,
    bad_inputs: AtomicU64,
    deadline_misses: AtomicU64,
}

fn ipc(e: impl std::fmt::Debug) -> String {
    format!("iceoryx2: {e:?}")
}

/// Start-up timings, ms.
#[derive(Clone, Copy, Debug, Default)]
pub struct Startup {
    /// Opening (mapping) the model file.
    pub map_ms: f64,
    /// Building the policy (configs, weights views, arena).
    pub policy_ms: f64,
    /// Creating the shared-memory services.
    pub ipc_ms: f64,
}

/// Runs the daemon until `stop` is set (m2tokd sets it on SIGINT/SIGTERM).
pub fn run(cfg: &DaemonConfig, stop: &AtomicBool) -> Result<(), String> {
    let t0 = Instant::now();
    let file = m2tok_weights::ModelFile::open(&cfg.model).map_err(|e| e.to_string())?;
    if cfg.mlock {
        file.lock_in_memory().map_err(|e| e.to_string())?;
    }
    let mut startup = Startup {
        map_ms: t0.elapsed().as_secs_f64() * 1e3,
        ..Startup::default()
    };
    let t1 = Instant::now();
    let opts = PolicyOptions {
        frame_width: cfg.frame_width,
        frame_height: cfg.frame_height,
        threads: cfg.threads,
        amx: cfg.amx,
        ..PolicyOptions::default()
    };
    let mut policy = Policy::load(&file, opts).map_err(|e| e.to_string())?;
    let tokenizer = TextTokenizer::from_model_file(&file).map_err(|e| e.to_string())?;
    startup.policy_ms = t1.elapsed().as_secs_f64() * 1e3;

    let t2 = Instant::now();
    // Termination is the caller's `stop` flag (m2tokd sets it from SIGINT/SIGTERM):
    // iceoryx2's own signal check (`Node::wait`) allocates on every call.
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc)?;
    let [obs_name, chunk_name, health_name] = service_names(&cfg.prefix);
    let name = |n: &str| -> Result<ServiceName, String> { n.try_into().map_err(ipc) };
    let obs_svc = node
        .service_builder(&name(&obs_name)?)
        .publish_subscribe::<ObservationMsg>()
        .subscriber_max_buffer_size(2)
        .open_or_create()
        .map_err(ipc)?;
    let chunk_svc = node
        .service_builder(&name(&chunk_name)?)
        .publish_subscribe::<ChunkMsg>()
        .open_or_create()
        .map_err(ipc)?;
    let observations = obs_svc.subscriber_builder().create().map_err(ipc)?;
    let chunks = chunk_svc.publisher_builder().create().map_err(ipc)?;
    startup.ipc_ms = t2.elapsed().as_secs_f64() * 1e3;

    let mut arms = Vec::new();
    for a in &cfg.arms {
        arms.push(match &a.iface {
            Some(iface) => Some(PiperArm::open(iface, a.limits).map_err(|e| e.to_string())?),
            None => None,
        });
    }
    for arm in arms.iter_mut().flatten() {
        arm.enable(50).map_err(|e| e.to_string())?;
    }
    eprintln!(
        "m2tokd: ready in {:.1} ms (map {:.1} ms, policy {:.1} ms, ipc {:.1} ms); serving {obs_name} → {chunk_name}, health on {health_name}; {} Hz control, AMX {}",
        t0.elapsed().as_secs_f64() * 1e3,
        startup.map_ms,
        startup.policy_ms,
        startup.ipc_ms,
        cfg.control_hz,
        if policy.uses_amx() { "on" } else { "off" }
    );

    let handoff = Mutex::new(Handoff {
        actions: [[0.0; JOINTS]; CHUNK_STEPS],
        obs_seq: 0,
        capture_ns: 0,
        stage_us: [0.0; STAGES],
        fresh: false,
    });
    let stats = Stats::default();
    let start_ns = monotonic_ns();
    let period_ns = (1e9 / cfg.control_hz) as u64;
    let done = AtomicBool::new(false);

    std::thread::scope(|s| -> Result<(), String> {
        // Control loop.
        let (health_name, handoff, stats, done, arms) =
            (&health_name, &handoff, &stats, &done, &mut arms);
        let control = s.spawn(move || {
            // iceoryx2 ports stay on the thread that made them: the control loop has its
            // own node for the health service.
            let node = NodeBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(ipc)?;
            let health = node
                .service_builder(&health_name.as_str().try_into().map_err(ipc)?)
                .publish_subscribe::<HealthMsg>()
                .open_or_create()
                .map_err(ipc)?
                .publisher_builder()
                .create()
                .map_err(ipc)?;
            control_loop(
                cfg, arms, handoff, stats, &health, done, start_ns, period_ns,
            )
        });

        // Inference loop (this thread).
        let mut chunk = vec![0.0f32; policy.chunk_len()];
        let mut text_ids: Vec<u32> = Vec::with_capacity(1024);
        let mut last_text = [0u8; m2tok_client::msg::MAX_INSTRUCTION_BYTES];
        let mut last_len = usize::MAX;
        let mut last_clean = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            // The newest observation; older ones are dropped unprocessed.
            let mut newest = None;
            while let Ok(Some(sample)) = observations.receive() {
                newest = Some(sample);
            }
            let Some(sample) = newest else {
                std::thread::sleep(Duration::from_micros(200));
                if last_clean.elapsed() > Duration::from_secs(1) {
                    clean_dead_nodes();
                    last_clean = Instant::now();
                }
                continue;
            };
            let received_ns = monotonic_ns();
            let msg: &ObservationMsg = sample.payload();
            let mut out = ChunkMsg {
                header: Header::new(Kind::Chunk, ChunkMsg::SIZE),
                error: 0,
                obs_seq: msg.seq,
                obs_capture_ns: msg.capture_ns,
                received_ns,
                published_ns: 0,
                stage_us: [0.0; STAGES],
                actions: [[0.0; JOINTS]; CHUNK_STEPS],
            };
            match msg.validate() {
                Err(_) => out.error = error_code::BAD_MESSAGE,
                Ok((frame, text)) => {
                    let tb = text.as_bytes();
                    if tb.len() != last_len || tb != &last_text[..tb.len()] {
                        // A new instruction: tokenized once, outside the control loop.
                        match tokenizer.encode(text) {
                            Ok(ids) => {
                                text_ids.clear();
                                text_ids.extend_from_slice(&ids);
                                last_text[..tb.len()].copy_from_slice(tb);
                                last_len = tb.len();
                            }
                            Err(_) => out.error = error_code::BAD_TEXT,
                        }
                    }
                    if out.error == 0 {
                        let obs = Observation {
                            frame,
                            qpos: &msg.qpos,
                            text: &text_ids,
                        };
                        match policy.step(&obs, &mut chunk) {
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
                                for (row, src) in
                                    out.actions.iter_mut().zip(chunk.chunks_exact(JOINTS))
                                {
                                    row.copy_from_slice(src);
                                }
                                stats.steps.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(_) => out.error = error_code::BAD_INPUT,
                        }
                    }
                }
            }
            if out.error != 0 {
                stats.bad_inputs.fetch_add(1, Ordering::Relaxed);
            }
            drop(sample);
            out.published_ns = monotonic_ns();
            if out.error == 0
                && let Ok(mut h) = handoff.lock()
            {
                h.actions = out.actions;
                h.obs_seq = out.obs_seq;
                h.capture_ns = out.obs_capture_ns;
                h.stage_us = out.stage_us;
                h.fresh = true;
            }
            if let Ok(s) = chunks.loan_uninit() {
                let _ = s.write_payload(out).send();
            }
        }
        done.store(true, Ordering::Relaxed);
        match control.join() {
            Ok(r) => r,
            Err(_) => Err("control loop panicked".into()),
        }
    })?;
    for arm in arms.iter_mut().flatten() {
        let _ = arm.disable();
    }
    Ok(())
}

/// Removes the shared-memory resources of nodes whose process died (a client killed
/// mid-sample), so the services keep working for the others.
fn clean_dead_nodes() {
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

/// Control-tick jitter samples kept (a ring), for the health report and the exit summary.
const JITTER_RING: usize = 1 << 16;

#[allow(clippy::too_many_arguments)]
fn control_loop(
    cfg: &DaemonConfig,
    arms: &mut [Option<PiperArm>],
    handoff: &Mutex<Handoff>,
    stats: &Stats,
    health: &iceoryx2::port::publisher::Publisher<ipc::Service, HealthMsg, ()>,
    done: &AtomicBool,
    start_ns: u64,
    period_ns: u64,
) -> Result<(), String> {
    let mut player = ChunkPlayer::new(cfg.overlap.clone());
    let mut jitter = vec![0u32; JITTER_RING]; // µs late per tick
    let mut ticks = 0u64;
    let mut last_stage = [0.0f32; STAGES];
    let mut last_chunk_ns = 0u64;
    let mut state = 0u32;
    let deadline_ns = (cfg.deadline_ms * 1e6) as u64;
    let stale_ns = (cfg.stale_ms * 1e6) as u64;
    let mut hold_target = [0.0f32; JOINTS];
    while !done.load(Ordering::Relaxed) {
        let due = start_ns + ticks * period_ns;
        let now = monotonic_ns();
        if now < due {
            std::thread::sleep(Duration::from_nanos(due - now));
        }
        let now = monotonic_ns();
        jitter[(ticks as usize) % JITTER_RING] =
            ((now.saturating_sub(due)) / 1000).min(u32::MAX as u64) as u32;
        // A fresh chunk from the inference loop?
        let mut stale = false;
        if let Ok(mut h) = handoff.try_lock()
            && h.fresh
        {
            h.fresh = false;
            let capture_tick = h.capture_ns.saturating_sub(start_ns) / period_ns;
            stale = now.saturating_sub(h.capture_ns) > stale_ns;
            last_stage = h.stage_us;
            last_chunk_ns = now;
            if let Offer::TooLate { .. } = player.offer(&h.actions, h.obs_seq, capture_tick) {
                stats.deadline_misses.fetch_add(1, Ordering::Relaxed);
            }
        }
        let late = last_chunk_ns == 0 || now.saturating_sub(last_chunk_ns) > deadline_ns;
        let target = match player.advance() {
            Some(t) => {
                hold_target = t;
                t
            }
            None => hold_target,
        };
        let mut holding = late || stale;
        for (i, arm) in arms.iter_mut().enumerate() {
            if let Some(arm) = arm {
                let mut t7 = [0.0f32; 7];
                t7.copy_from_slice(&target[i * 7..(i + 1) * 7]);
                match arm.tick(&t7, late, stale) {
                    Ok(TickOutcome::Hold(_)) => holding = true,
                    Ok(_) => {}
                    Err(_) => holding = true, // bus gone: the arm keeps its last target
                }
                let _ = arm.poll_feedback();
            }
        }
        state = if holding { 1 } else { 0 };
        if ticks.is_multiple_of(5)
            && let Ok(s) = health.loan_uninit()
        {
            let _ = s
                .write_payload(HealthMsg {
                    header: Header::new(Kind::Health, HealthMsg::SIZE),
                    state,
                    heartbeat: ticks,
                    now_ns: now,
                    steps: stats.steps.load(Ordering::Relaxed),
                    deadline_misses: stats.deadline_misses.load(Ordering::Relaxed),
                    bad_inputs: stats.bad_inputs.load(Ordering::Relaxed),
                    last_stage_us: last_stage,
                })
                .send();
        }
        ticks += 1;
    }
    let n = (ticks as usize).min(JITTER_RING);
    let j = &mut jitter[..n];
    j.sort_unstable();
    if n > 0 {
        eprintln!(
            "m2tokd: {ticks} control ticks; lateness p50 {} µs, p99 {} µs, max {} µs; {} steps, {} deadline misses, {} bad inputs; last state {state}",
            j[n / 2],
            j[(n * 99) / 100],
            j[n - 1],
            stats.steps.load(Ordering::Relaxed),
            stats.deadline_misses.load(Ordering::Relaxed),
            stats.bad_inputs.load(Ordering::Relaxed)
        );
    }
    Ok(())
}
