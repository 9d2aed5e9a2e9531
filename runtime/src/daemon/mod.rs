//! The policy daemon `m2tokd`: observations in over iceoryx2, the policy on the newest one,
//! chunks out over iceoryx2 and to the arms at the control rate, health published.
//!
//! Two loops on two threads, sharing only a [`Shared`] handoff and counters. The inference
//! loop ([`inference::InferenceLoop`]) serves the newest observation; the control loop
//! ([`control::ControlLoop`]) ticks at `control_hz`, optionally pinned and in
//! `SCHED_FIFO` ([`realtime`]). Neither allocates after start-up (re-tokenizing a new
//! instruction aside); dead clients' resources are cleaned by a housekeeping thread, off
//! both loops. A refused observation gets a chunk with its error flag set, and the daemon
//! goes on serving. Each loop watches the other: if the control thread ends or panics the
//! daemon stops with an error, and if the inference loop panics the control loop is
//! stopped too, so no half of the daemon runs on alone.

pub mod config;
pub mod control;
pub mod inference;
pub mod realtime;
pub mod schedule;
pub mod services;
pub mod watch;

use crate::robot::RobotError;
use crate::text::TextTokenizer;
use crate::vla::{Policy, PolicyOptions};
use config::DaemonConfig;
use control::ControlLoop;
use iceoryx2::prelude::*;
use inference::InferenceLoop;
use m2tok_client::monotonic_ns;
use m2tok_client::msg::{JOINTS, MAX_CHUNK_STEPS, STAGES};
use realtime::RtError;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Why the daemon could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration file could not be read or is invalid.
    #[error("config {path}: {reason}")]
    Config {
        /// The config file.
        path: String,
        /// What is wrong, with the key's path where there is one.
        reason: String,
    },
    /// The model file could not be opened or the policy not built from it.
    #[error("model {path}: {source}")]
    Model {
        /// The config's model file.
        path: String,
        /// Why the file or the policy was refused.
        source: crate::RuntimeError,
    },
    /// The shared-memory transport failed.
    #[error("iceoryx2: {0}")]
    Ipc(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// A thread of the daemon could not be started.
    #[error("cannot start the {thread} thread: {source}")]
    Spawn {
        /// Which thread.
        thread: &'static str,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The services under the prefix exist already.
    #[error(
        "services under {prefix:?} exist already: is another m2tokd serving this prefix? ({detail})"
    )]
    PrefixTaken {
        /// The config's prefix.
        prefix: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// An arm could not be opened or enabled.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// A real-time setting was refused and `rt_strict` is set.
    #[error("real-time setting: {0}")]
    Realtime(#[from] RtError),
    /// The model's chunk does not fit the chunk message.
    #[error(
        "the model's chunk has {got} values; the chunk message takes whole steps of 14 joints, at most {want} values (64 steps)"
    )]
    ChunkShape {
        /// Values per chunk of the model.
        got: usize,
        /// Most values a chunk message holds.
        want: usize,
    },
    /// A loop's thread panicked.
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
    /// The control thread ended while the daemon was serving.
    #[error("the control thread stopped while serving: {0}")]
    ControlStopped(String),
}

fn ipc(e: impl std::error::Error + Send + Sync + 'static) -> DaemonError {
    DaemonError::Ipc(Box::new(e))
}

/// A transport failure described in words (an iceoryx2 error rendered with its context).
fn ipc_msg(msg: String) -> DaemonError {
    DaemonError::Ipc(msg.into())
}

/// Exit codes of m2tokd: 78 (EX_CONFIG) for a bad configuration, 1 otherwise; a usage error
/// is 2 and a fault on the model's memory 70 (EX_SOFTWARE, from the signal handler).
impl m2tok_weights::cli::ExitStatus for DaemonError {
    fn exit_code(&self) -> u8 {
        match self {
            DaemonError::Config { .. } => 78,
            _ => 1,
        }
    }
}

/// Error codes in [`m2tok_client::ChunkMsg::error`] (defined beside the messages).
pub use m2tok_client::msg::error as error_code;

/// The newest chunk, handed from the inference loop to the control loop.
#[derive(Clone, Copy)]
struct Handoff {
    /// The first `steps` rows are the chunk.
    actions: [[f32; JOINTS]; MAX_CHUNK_STEPS],
    steps: usize,
    obs_seq: u64,
    session: u64,
    capture_ns: u64,
    stage_us: [f32; STAGES],
    fresh: bool,
}

/// Counters both loops update, read for health.
struct Stats {
    steps: AtomicU64,
    bad_inputs: AtomicU64,
    deadline_misses: AtomicU64,
    /// Observations superseded before they were served.
    dropped_observations: AtomicU64,
    /// Chunks taken by the control loop with `d` of their actions already in the past
    /// (`d` below the chunk's steps), at index `d`; the last index counts the chunks that
    /// came too late to play.
    delays: [AtomicU64; MAX_CHUNK_STEPS + 1],
    /// LM decode passes, speculative draft tokens and accepted ones, over all steps.
    decode_passes: AtomicU64,
    drafted_tokens: AtomicU64,
    accepted_tokens: AtomicU64,
}

impl Default for Stats {
    /// Every counter zero (derived `Default` stops at arrays of 32).
    fn default() -> Self {
        Stats {
            steps: AtomicU64::new(0),
            bad_inputs: AtomicU64::new(0),
            deadline_misses: AtomicU64::new(0),
            dropped_observations: AtomicU64::new(0),
            delays: std::array::from_fn(|_| AtomicU64::new(0)),
            decode_passes: AtomicU64::new(0),
            drafted_tokens: AtomicU64::new(0),
            accepted_tokens: AtomicU64::new(0),
        }
    }
}

/// What the two loops share: the newest chunk, the counters and two flags. Made once at
/// start.
pub struct Shared {
    handoff: Mutex<Handoff>,
    stats: Stats,
    /// The e-stop is latched (set by the control loop; the inference loop answers
    /// `ESTOPPED`).
    estop: AtomicBool,
    /// The model failed on a valid observation (set by the inference loop, shown in
    /// health).
    model_fault: AtomicBool,
    /// The control loop's state, hold reasons and faults, for the operator's log.
    status: watch::Status,
    /// The loops' newest failures, for the operator's log.
    notes: watch::Notes,
}

impl Shared {
    /// No chunk yet, counters at zero.
    pub fn new() -> Arc<Self> {
        Arc::new(Shared {
            handoff: Mutex::new(Handoff {
                actions: [[0.0; JOINTS]; MAX_CHUNK_STEPS],
                steps: 0,
                obs_seq: 0,
                session: 0,
                capture_ns: 0,
                stage_us: [0.0; STAGES],
                fresh: false,
            }),
            stats: Stats::default(),
            estop: AtomicBool::new(false),
            model_fault: AtomicBool::new(false),
            status: watch::Status::default(),
            notes: watch::Notes::default(),
        })
    }

    /// Chunks the control loop took per delay in consumed actions (index `d` for `d` of
    /// their actions in the past; the last index, [`MAX_CHUNK_STEPS`]: too late to play at
    /// all).
    pub fn delay_histogram(&self) -> [u64; MAX_CHUNK_STEPS + 1] {
        std::array::from_fn(|i| self.stats.delays[i].load(Ordering::Relaxed))
    }

    /// Decode passes, draft tokens and accepted draft tokens over all policy steps.
    pub fn decode_counters(&self) -> (u64, u64, u64) {
        let s = &self.stats;
        (
            s.decode_passes.load(Ordering::Relaxed),
            s.drafted_tokens.load(Ordering::Relaxed),
            s.accepted_tokens.load(Ordering::Relaxed),
        )
    }

    /// Policy steps run, observations refused, chunks that came too late to play.
    pub fn counters(&self) -> (u64, u64, u64) {
        let s = &self.stats;
        (
            s.steps.load(Ordering::Relaxed),
            s.bad_inputs.load(Ordering::Relaxed),
            s.deadline_misses.load(Ordering::Relaxed),
        )
    }
}

/// Start-up timings, ms.
#[derive(Clone, Copy, Debug, Default)]
pub struct Startup {
    /// Opening (mapping) the model file.
    pub map_ms: f64,
    /// Building the policy (configs, weights views, arena) and the text tokenizer.
    pub policy_ms: f64,
    /// Creating the shared-memory services and opening the arms.
    pub ipc_ms: f64,
}

/// Opens the policy and its tokenizer from the model file with the config's options.
pub fn load_policy<'f>(
    cfg: &DaemonConfig,
    file: &'f m2tok_weights::ModelFile,
) -> Result<(Policy<'f>, TextTokenizer), DaemonError> {
    let opts = PolicyOptions {
        frame_width: cfg.frame_width,
        frame_height: cfg.frame_height,
        threads: cfg.threads,
        amx: cfg.amx,
        pack_amx_weights: cfg.amx_pack,
        bf16_dot: cfg.bf16_dot,
        int8_activations: cfg.int8,
        drafter: cfg.drafter,
        max_draft: cfg.max_draft,
        draft_fallback: cfg.draft_fallback,
        ..PolicyOptions::default()
    };
    let model_err = |source| DaemonError::Model {
        path: cfg.model.display().to_string(),
        source,
    };
    let policy = Policy::load(file, opts).map_err(model_err)?;
    let tokenizer = TextTokenizer::from_model_file(file).map_err(model_err)?;
    Ok((policy, tokenizer))
}

/// Applies a real-time setting: a refusal is an error under `rt_strict`, else a warning.
fn apply_rt(cfg: &DaemonConfig, r: Result<(), RtError>) -> Result<(), DaemonError> {
    match r {
        Err(e) if cfg.rt_strict => Err(e.into()),
        Err(e) => {
            log::warn!(target: "m2tokd", "{e}; going on without it (set rt_strict to refuse)");
            Ok(())
        }
        Ok(()) => Ok(()),
    }
}

/// The control thread's real-time settings from the config.
fn control_thread_rt(cfg: &DaemonConfig) -> Result<(), DaemonError> {
    if let Some(cpu) = cfg.control_cpu {
        apply_rt(cfg, realtime::pin_current_thread(cpu))?;
    }
    if let Some(p) = cfg.control_priority {
        apply_rt(cfg, realtime::set_fifo_priority(p))?;
    }
    apply_rt(cfg, realtime::tight_timer_slack())
}

/// Runs the daemon until `stop` is set (m2tokd sets it on SIGINT/SIGTERM).
pub fn run(cfg: &DaemonConfig, stop: &AtomicBool) -> Result<(), DaemonError> {
    let t0 = Instant::now();
    // Refuse a live daemon's prefix before the seconds a model load takes.
    services::claim_prefix(&cfg.prefix)?;
    let file = if cfg.model_copy {
        m2tok_weights::ModelFile::open_sealed_copy(&cfg.model)
    } else {
        m2tok_weights::ModelFile::open(&cfg.model)
    }
    .map_err(|e| DaemonError::Model {
        path: cfg.model.display().to_string(),
        source: e.into(),
    })?;
    if cfg.mlock {
        let r = file.lock_in_memory().map_err(|e| RtError::Refused {
            what: "mlock of the weights",
            source: std::io::Error::other(e.to_string()),
        });
        apply_rt(cfg, r)?;
    }
    let mut startup = Startup {
        map_ms: t0.elapsed().as_secs_f64() * 1e3,
        ..Startup::default()
    };
    // Before the policy creates its pool threads, which inherit both settings.
    if let Some(cpus) = &cfg.compute_cpus {
        apply_rt(cfg, realtime::pin_current_thread_to(cpus))?;
    }
    if let Some(n) = cfg.compute_nice {
        apply_rt(cfg, realtime::set_nice(n))?;
    }
    let t1 = Instant::now();
    let (policy, tokenizer) = load_policy(cfg, &file)?;
    startup.policy_ms = t1.elapsed().as_secs_f64() * 1e3;

    let t2 = Instant::now();
    // Services of a daemon that died under this prefix would block ours.
    services::claim_prefix(&cfg.prefix)?;
    let shared = Shared::new();
    let start_ns = monotonic_ns();
    let done = AtomicBool::new(false);
    let (opened_tx, opened_rx) = std::sync::mpsc::sync_channel::<bool>(1);

    std::thread::scope(|s| -> Result<(), DaemonError> {
        let (done, shared_c) = (&done, shared.clone());
        let control = std::thread::Builder::new()
            .name("m2tokd-control".into())
            .spawn_scoped(
                s,
                move || -> Result<Option<control::Lateness>, DaemonError> {
                    let opened = control_thread_rt(cfg)
                        .and_then(|()| ControlLoop::open(cfg, shared_c, start_ns));
                    let mut ctl = match opened {
                        Ok(c) => {
                            let _ = opened_tx.send(true);
                            c
                        }
                        Err(e) => {
                            let _ = opened_tx.send(false);
                            return Err(e);
                        }
                    };
                    ctl.run(done);
                    ctl.shutdown();
                    Ok(ctl.lateness())
                },
            )
            .map_err(|source| DaemonError::Spawn {
                thread: "control",
                source,
            })?;
        let join_control = |control: std::thread::ScopedJoinHandle<'_, _>| match control.join() {
            Ok(r) => r,
            Err(_) => Err(DaemonError::Panicked("control")),
        };
        // The health board exists before the observation service, so a client that
        // connects finds every service.
        if opened_rx.recv() != Ok(true) {
            return join_control(control).map(|_| ());
        }
        // Whatever ends this scope (an error or a panic of the inference loop), the
        // control and housekeeping threads are told to stop, or the scope would wait for
        // them for ever.
        struct DoneOnDrop<'a>(&'a AtomicBool);
        impl Drop for DoneOnDrop<'_> {
            fn drop(&mut self) {
                self.0.store(true, Ordering::Relaxed);
            }
        }
        let _done_guard = DoneOnDrop(done);
        let mut inference = match InferenceLoop::open(cfg, policy, tokenizer, shared.clone()) {
            Ok(l) => l,
            Err(e) => {
                done.store(true, Ordering::Relaxed);
                let _ = join_control(control);
                return Err(e);
            }
        };
        startup.ipc_ms = t2.elapsed().as_secs_f64() * 1e3;
        if cfg.mlock {
            apply_rt(cfg, realtime::lock_all_memory())?;
        }
        let names = m2tok_client::service_names(&cfg.prefix);
        log::info!(
            target: "m2tokd",
            "ready in {:.1} ms ({} {:.1} ms, policy {:.1} ms, ipc {:.1} ms); serving {} → {}, health on {}; {} Hz control{}{}, AMX {}{}, AVX-512 BF16 {}, int8 activations {}",
            t0.elapsed().as_secs_f64() * 1e3,
            if cfg.model_copy {
                "sealed model copy"
            } else {
                "map"
            },
            startup.map_ms,
            startup.policy_ms,
            startup.ipc_ms,
            names.observation,
            names.chunk,
            names.health,
            cfg.control_hz,
            cfg.control_cpu
                .map_or(String::new(), |c| format!(" on CPU {c}")),
            cfg.control_priority
                .map_or(String::new(), |p| format!(", SCHED_FIFO {p}"))
                + &cfg
                    .compute_nice
                    .map_or(String::new(), |n| format!(", policy threads nice {n}")),
            if inference.uses_amx() { "on" } else { "off" },
            match inference.packed_weight_bytes() {
                0 => String::new(),
                b => format!(" ({:.1} MB of weights packed as tiles)", b as f64 / 1e6),
            },
            if inference.uses_bf16_dot() { "on" } else { "off" },
            if inference.uses_int8() { "on" } else { "off" }
        );

        let housekeeping = std::thread::Builder::new()
            .name("m2tokd-housekeeping".into())
            .spawn_scoped(s, || {
                // The operator's log of what the loops noted (every 20 ms), and dead
                // clients' shared memory found and removed (every second), here, where
                // formatting, writing and the allocations that listing nodes makes stay
                // off both loops.
                let mut w = watch::Watch::new();
                let mut log_line = |level: log::Level, args: std::fmt::Arguments<'_>| {
                    log::log!(target: "m2tokd", level, "{args}");
                };
                while !done.load(Ordering::Relaxed) {
                    for _ in 0..50 {
                        if done.load(Ordering::Relaxed) {
                            return;
                        }
                        std::thread::sleep(Duration::from_millis(20));
                        w.poll(&shared, Instant::now(), &mut log_line);
                    }
                    clean_dead_nodes();
                }
            })
            .map_err(|source| DaemonError::Spawn {
                thread: "housekeeping",
                source,
            })?;

        let mut control_died = false;
        while !stop.load(Ordering::Relaxed) {
            if control.is_finished() {
                // Nothing commands or watches the arms any more: stop serving.
                control_died = true;
                break;
            }
            if inference.cycle() == inference::Cycle::Idle {
                // Woken by a client's event; the timeout keeps `stop` checked and serves
                // a client that publishes without notifying.
                inference.wait_for_observation(Duration::from_millis(2));
            }
        }
        done.store(true, Ordering::Relaxed);
        let _ = housekeeping.join();
        if control_died {
            let why = match join_control(control) {
                Ok(_) => "it returned".to_string(),
                Err(e) => e.to_string(),
            };
            return Err(DaemonError::ControlStopped(why));
        }
        let lateness = join_control(control)?;
        let (steps, bad, misses) = shared.counters();
        let h = shared.delay_histogram();
        let (played, late) = (&h[..MAX_CHUNK_STEPS], h[MAX_CHUNK_STEPS]);
        let taken: u64 = played.iter().sum();
        if taken + late > 0 {
            let mean = played
                .iter()
                .enumerate()
                .map(|(d, &n)| d as f64 * n as f64)
                .sum::<f64>()
                / taken.max(1) as f64;
            // Up to the largest delay seen: a chunk of 8 steps prints 8 bins, not 64.
            let shown = played.iter().rposition(|&n| n > 0).map_or(0, |i| i + 1);
            log::info!(
                target: "m2tokd",
                "chunk delay in consumed actions: mean {mean:.2}; histogram 0..{} {:?}, too late {late}",
                shown.saturating_sub(1),
                &played[..shown]
            );
        }
        let (passes, drafted, accepted) = shared.decode_counters();
        if steps > 0 {
            log::info!(
                target: "m2tokd",
                "decoding: {:.2} LM passes per step; {drafted} draft tokens, {accepted} accepted ({:.1} %)",
                passes as f64 / steps as f64,
                100.0 * accepted as f64 / drafted.max(1) as f64
            );
        }
        if let Some(l) = lateness {
            log::info!(
                target: "m2tokd",
                "{} control ticks; lateness p50 {} µs, p99 {} µs, max {} µs; {steps} steps, {misses} deadline misses, {bad} bad inputs",
                l.ticks, l.p50_us, l.p99_us, l.max_us
            );
            log::info!(
                target: "m2tokd",
                "lateness histogram: ticks below {:?} µs, and above: {:?}",
                control::LATENESS_BUCKETS_US,
                l.histogram
            );
        }
        Ok(())
    })
}

pub use m2tok_client::clean_dead_nodes;

/// Installs handlers that turn a fatal memory fault (SIGBUS: a mapped file shrank under
/// the daemon; SIGSEGV) into one log line and exit code 70 instead of a silent death.
/// The arms then receive no further frames and hold their last target. Call once, from
/// `main`.
pub fn install_fatal_signal_handlers() {
    extern "C" fn on_fatal(sig: libc::c_int) {
        let msg: &[u8] = if sig == libc::SIGBUS {
            b"m2tokd: fatal: SIGBUS: a mapped file shrank under the daemon (was the model file truncated? the default model_copy prevents this); the arms get no further commands and hold\n"
        } else {
            b"m2tokd: fatal: SIGSEGV; the arms get no further commands and hold\n"
        };
        // SAFETY: write and _exit are async-signal-safe.
        unsafe {
            libc::write(2, msg.as_ptr().cast(), msg.len());
            libc::_exit(70);
        }
    }
    for sig in [libc::SIGBUS, libc::SIGSEGV] {
        // SAFETY: the handler only calls async-signal-safe functions.
        unsafe { libc::signal(sig, on_fatal as *const () as libc::sighandler_t) };
    }
}
