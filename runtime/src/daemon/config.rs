//! The daemon's configuration file (JSON): model, service prefix, control rate, frame
//! size, timing limits, chunk overlap policy and the arms.
//!
//! Strict: an unknown key, a value of the wrong type or outside its range is an error
//! naming the key (`arms[0].cann: unknown field ...`), never a silent default. Every key
//! but `model` has a default; [`KEYS`] lists them all (the README documents each).

use crate::robot::{ARM_DOF, ArmLimits};
use crate::vla::Drafter;
use serde::Deserialize;
use std::path::PathBuf;

/// How the next chunk takes over from the one playing.
#[derive(Clone, Debug, PartialEq)]
pub enum Overlap {
    /// Switch at once, skipping the new chunk's steps that lie in the past.
    Switch,
    /// Blend the overlapping steps: step `i` of the overlap is `w[i]·new + (1 − w[i])·old`.
    Blend(Vec<f32>),
    /// Temporal ensembling (ACT): each tick's target is the mean of every kept chunk's step
    /// for that tick, weighted `exp(−m·i)` for its `i`-th oldest prediction (`m` per
    /// prediction; `m > 0` trusts older chunks more, `0` is the plain mean).
    Ensemble(f32),
}

/// Where one arm's commands go.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ArmOutput {
    /// A SocketCAN interface (`can0`).
    Can(String),
    /// An already open SocketCAN-compatible socket inherited as this file descriptor (a
    /// supervisor that opens the bus for the daemon, and the fault-injection tests).
    CanFd(i32),
    /// No hardware: a simulated robot applies the chunks itself.
    Simulated,
}

impl std::fmt::Display for ArmOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ArmOutput::Can(i) => write!(f, "CAN {i}"),
            ArmOutput::CanFd(fd) => write!(f, "CAN socket fd {fd}"),
            ArmOutput::Simulated => write!(f, "simulated (no CAN output)"),
        }
    }
}

/// One arm's output.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmConfig {
    /// Where its commands go.
    pub output: ArmOutput,
    /// Joint limits and speed limits.
    pub limits: ArmLimits,
}

/// Everything `m2tokd` needs.
#[derive(Clone, Debug, PartialEq)]
pub struct DaemonConfig {
    /// Model file.
    pub model: PathBuf,
    /// Serve a sealed in-memory copy of the model file instead of mapping the file itself,
    /// so truncating or rewriting the file cannot fault the daemon (default on).
    pub model_copy: bool,
    /// Service-name prefix (`m2tok` → `m2tok/observation`, `m2tok/chunk`, `m2tok/health`).
    pub prefix: String,
    /// Control ticks per second (1..=1000).
    pub control_hz: f64,
    /// Camera frame size, pixels; observations of another size are refused.
    pub frame_width: usize,
    /// See `frame_width`.
    pub frame_height: usize,
    /// Compute threads of the policy (1..=64).
    pub threads: usize,
    /// AMX BF16 for prefill-sized products.
    pub amx: bool,
    /// With AMX, lay the product weights out as AMX tiles at load (~2 bytes per weight
    /// more memory, faster vision and prefill; see `PolicyOptions::pack_amx_weights`).
    pub amx_pack: bool,
    /// AVX-512 BF16 (`vdpbf16ps`) for products of BF16 weights where the CPU
    /// has it (see `PolicyOptions::bf16_dot`); on by default, as AMX is.
    pub bf16_dot: bool,
    /// int8 activations for decode products with Q8_0/Q4_0 weights (every vector
    /// instruction set; on by default, not exact, see `PolicyOptions::int8_activations`).
    pub int8: bool,
    /// Exact speculative decoding from the previous step's answer (`"drafter":
    /// "previous"`); `Off` by default. The chunks are bit-identical either way.
    pub drafter: Drafter,
    /// Most action slots one verify pass decides (2..=64; see `PolicyOptions::max_draft`).
    pub max_draft: usize,
    /// Drafts are switched off while they do not pay (see
    /// `PolicyOptions::draft_fallback`); on by default.
    pub draft_fallback: bool,
    /// Lock the weights, then every mapped page (`mlockall`), in memory.
    pub mlock: bool,
    /// Pin the control loop's thread to this CPU.
    pub control_cpu: Option<usize>,
    /// Run the control loop's thread in `SCHED_FIFO` at this priority (1..=99).
    pub control_priority: Option<i32>,
    /// Restrict the inference thread and the policy's pool threads to these CPUs.
    pub compute_cpus: Option<Vec<usize>>,
    /// Nice value (−20..=19) of the inference thread and the policy's pool threads.
    pub compute_nice: Option<i32>,
    /// A refused real-time setting (pinning, priority, mlock) stops the daemon instead of
    /// being logged.
    pub rt_strict: bool,
    /// A chunk whose observation was captured longer ago than this is late: hold, ms.
    pub deadline_ms: f64,
    /// A chunk whose observation was already this old when the chunk arrived is stale:
    /// dropped, hold, ms.
    pub stale_ms: f64,
    /// A gap between control ticks longer than this is a stall: fault, hold until a chunk
    /// observed after it, ms (at least 2 control periods).
    pub stall_ms: f64,
    /// An arm whose feedback is older than this is not commanded, ms.
    pub feedback_timeout_ms: f64,
    /// Chunk overlap policy.
    pub overlap: Overlap,
    /// Arms, left first.
    pub arms: Vec<ArmConfig>,
}

/// Every top-level key of the config file.
pub const KEYS: &[&str] = &[
    "model",
    "model_copy",
    "prefix",
    "control_hz",
    "frame_width",
    "frame_height",
    "threads",
    "amx",
    "amx_pack",
    "bf16_dot",
    "int8",
    "drafter",
    "max_draft",
    "draft_fallback",
    "mlock",
    "control_cpu",
    "control_priority",
    "compute_cpus",
    "compute_nice",
    "rt_strict",
    "deadline_ms",
    "stale_ms",
    "stall_ms",
    "feedback_timeout_ms",
    "overlap",
    "blend_weights",
    "ensemble_decay",
    "arms",
];

/// Every key of an entry of `arms`.
pub const ARM_KEYS: &[&str] = &["can", "can_fd", "simulated", "min", "max", "max_speed"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    can: Option<String>,
    can_fd: Option<i32>,
    simulated: Option<bool>,
    min: Option<[f32; ARM_DOF]>,
    max: Option<[f32; ARM_DOF]>,
    max_speed: Option<[f32; ARM_DOF]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    model: PathBuf,
    model_copy: Option<bool>,
    prefix: Option<String>,
    control_hz: Option<f64>,
    frame_width: Option<usize>,
    frame_height: Option<usize>,
    threads: Option<usize>,
    amx: Option<bool>,
    amx_pack: Option<bool>,
    bf16_dot: Option<bool>,
    int8: Option<bool>,
    drafter: Option<String>,
    max_draft: Option<usize>,
    draft_fallback: Option<bool>,
    mlock: Option<bool>,
    control_cpu: Option<usize>,
    control_priority: Option<i32>,
    compute_cpus: Option<Vec<usize>>,
    compute_nice: Option<i32>,
    rt_strict: Option<bool>,
    deadline_ms: Option<f64>,
    stale_ms: Option<f64>,
    stall_ms: Option<f64>,
    feedback_timeout_ms: Option<f64>,
    overlap: Option<String>,
    blend_weights: Option<Vec<f32>>,
    ensemble_decay: Option<f32>,
    arms: Option<Vec<RawArm>>,
}

fn bad(key: &str, msg: impl std::fmt::Display) -> String {
    format!("config: {key}: {msg}")
}

/// `v` (default `d`) checked to lie in `lo..=hi`.
fn ranged<T: PartialOrd + Copy + std::fmt::Display>(
    key: &str,
    v: Option<T>,
    d: T,
    lo: T,
    hi: T,
) -> Result<T, String> {
    let v = v.unwrap_or(d);
    // Written so that NaN fails too.
    if v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(bad(key, format!("{v} is outside {lo}..={hi}")))
    }
}

fn arm_from(i: usize, a: RawArm) -> Result<ArmConfig, String> {
    let key = |k: &str| format!("arms[{i}].{k}");
    let output = match (a.can, a.can_fd, a.simulated) {
        (Some(c), None, None | Some(false)) => {
            if c.is_empty() || c.len() > 15 || c.contains('/') {
                return Err(bad(&key("can"), format!("{c:?} is not an interface name")));
            }
            ArmOutput::Can(c)
        }
        (None, Some(fd), None | Some(false)) => {
            if fd < 3 {
                return Err(bad(
                    &key("can_fd"),
                    format!("{fd} is not an inherited socket"),
                ));
            }
            ArmOutput::CanFd(fd)
        }
        (None, None, Some(true)) => ArmOutput::Simulated,
        _ => {
            return Err(bad(
                &format!("arms[{i}]"),
                "name exactly one output: \"can\": \"can0\", \"can_fd\": N or \"simulated\": true",
            ));
        }
    };
    let mut l = ArmLimits::piper();
    l.min = a.min.unwrap_or(l.min);
    l.max = a.max.unwrap_or(l.max);
    l.max_speed = a.max_speed.unwrap_or(l.max_speed);
    l.validate().map_err(|e| bad(&format!("arms[{i}]"), e))?;
    Ok(ArmConfig { output, limits: l })
}

impl DaemonConfig {
    /// Parses the JSON text of a config file; every field but `model` has a default.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let r: Raw = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." {
                format!("config: {inner}")
            } else {
                bad(&path, inner)
            }
        })?;
        let overlap_name = r.overlap.as_deref().unwrap_or("switch");
        if r.blend_weights.is_some() && overlap_name != "blend" {
            return Err(bad(
                "blend_weights",
                "only used with \"overlap\": \"blend\"",
            ));
        }
        if r.ensemble_decay.is_some() && overlap_name != "ensemble" {
            return Err(bad(
                "ensemble_decay",
                "only used with \"overlap\": \"ensemble\"",
            ));
        }
        let overlap = match overlap_name {
            "switch" => Overlap::Switch,
            "blend" => match r.blend_weights {
                Some(w)
                    if !w.is_empty()
                        && w.len() <= 8
                        && w.iter().all(|v| (0.0..=1.0).contains(v)) =>
                {
                    Overlap::Blend(w)
                }
                Some(_) => return Err(bad("blend_weights", "needs 1..=8 weights in [0, 1]")),
                None => return Err(bad("overlap", "\"blend\" needs blend_weights")),
            },
            // ACT's default is 0.01; beyond ±10 one prediction has all the weight.
            "ensemble" => Overlap::Ensemble(ranged(
                "ensemble_decay",
                r.ensemble_decay,
                0.01,
                -10.0,
                10.0,
            )?),
            o => {
                return Err(bad(
                    "overlap",
                    format!("{o:?} is not switch, blend or ensemble"),
                ));
            }
        };
        let drafter = match r.drafter.as_deref().unwrap_or("off") {
            "off" => Drafter::Off,
            "previous" => Drafter::PreviousAnswer,
            "motion" => Drafter::MotionVelocity,
            "motion-hold" => Drafter::MotionHold,
            "jacobi" => Drafter::Jacobi,
            d => {
                return Err(bad(
                    "drafter",
                    format!("{d:?} is not off, previous, motion, motion-hold or jacobi"),
                ));
            }
        };
        let arms: Vec<ArmConfig> = match r.arms {
            None => (0..2)
                .map(|_| ArmConfig {
                    output: ArmOutput::Simulated,
                    limits: ArmLimits::piper(),
                })
                .collect(),
            Some(a) if a.len() == 2 => a
                .into_iter()
                .enumerate()
                .map(|(i, a)| arm_from(i, a))
                .collect::<Result<_, _>>()?,
            Some(a) => {
                return Err(bad(
                    "arms",
                    format!("lists {} arms, needs 2 (left, right)", a.len()),
                ));
            }
        };
        if let (ArmOutput::CanFd(a), ArmOutput::CanFd(b)) = (&arms[0].output, &arms[1].output)
            && a == b
        {
            return Err(bad("arms[1].can_fd", "both arms on one socket"));
        }
        let prefix = r.prefix.unwrap_or_else(|| "m2tok".into());
        if prefix.is_empty()
            || prefix.len() > 64
            || prefix.starts_with('/')
            || !prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_/.".contains(c))
        {
            return Err(bad(
                "prefix",
                format!("{prefix:?}: 1..=64 of A-Z a-z 0-9 - _ . /, not starting with /"),
            ));
        }
        let control_hz = ranged("control_hz", r.control_hz, 50.0, 1.0, 1000.0)?;
        let period_ms = 1e3 / control_hz;
        let stall_ms = ranged(
            "stall_ms",
            r.stall_ms,
            (5.0 * period_ms).max(100.0),
            2.0 * period_ms,
            10_000.0,
        )?;
        let compute_cpus = match r.compute_cpus {
            None => None,
            Some(c) if c.is_empty() || c.len() > 1024 || c.iter().any(|&c| c >= 4096) => {
                return Err(bad(
                    "compute_cpus",
                    "must list 1..=1024 CPU numbers below 4096",
                ));
            }
            Some(c) => Some(c),
        };
        let opt = |key: &str, v: Option<i64>, lo: i64, hi: i64| -> Result<Option<i64>, String> {
            v.map(|v| ranged(key, Some(v), v, lo, hi)).transpose()
        };
        Ok(DaemonConfig {
            model: r.model,
            model_copy: r.model_copy.unwrap_or(true),
            prefix,
            control_hz,
            frame_width: ranged(
                "frame_width",
                r.frame_width,
                640,
                1,
                m2tok_client::msg::MAX_FRAME_WIDTH,
            )?,
            frame_height: ranged(
                "frame_height",
                r.frame_height,
                480,
                1,
                m2tok_client::msg::MAX_FRAME_HEIGHT,
            )?,
            threads: ranged("threads", r.threads, 2, 1, 64)?,
            amx: r.amx.unwrap_or(true),
            amx_pack: r.amx_pack.unwrap_or(true),
            bf16_dot: r.bf16_dot.unwrap_or(true),
            int8: r.int8.unwrap_or(true),
            drafter,
            max_draft: ranged("max_draft", r.max_draft, 16, 2, 64)?,
            draft_fallback: r.draft_fallback.unwrap_or(true),
            mlock: r.mlock.unwrap_or(false),
            control_cpu: opt("control_cpu", r.control_cpu.map(|v| v as i64), 0, 4095)?
                .map(|v| v as usize),
            control_priority: opt("control_priority", r.control_priority.map(i64::from), 1, 99)?
                .map(|v| v as i32),
            compute_cpus,
            compute_nice: opt("compute_nice", r.compute_nice.map(i64::from), -20, 19)?
                .map(|v| v as i32),
            rt_strict: r.rt_strict.unwrap_or(false),
            deadline_ms: ranged("deadline_ms", r.deadline_ms, 1000.0, 1.0, 60_000.0)?,
            stale_ms: ranged("stale_ms", r.stale_ms, 500.0, 1.0, 60_000.0)?,
            stall_ms,
            feedback_timeout_ms: ranged(
                "feedback_timeout_ms",
                r.feedback_timeout_ms,
                500.0,
                10.0,
                10_000.0,
            )?,
            overlap,
            arms,
        })
    }

    /// The control period, ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.control_hz) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(json: &str) -> String {
        DaemonConfig::from_json(json).expect_err(json)
    }

    #[test]
    fn defaults_and_good_configs() {
        let c = DaemonConfig::from_json(r#"{"model": "m.gguf"}"#).unwrap();
        assert_eq!(
            (
                c.control_hz,
                c.prefix.as_str(),
                c.overlap.clone(),
                c.model_copy
            ),
            (50.0, "m2tok", Overlap::Switch, true)
        );
        assert_eq!(c.arms.len(), 2);
        assert!(c.arms.iter().all(|a| a.output == ArmOutput::Simulated));
        assert_eq!((c.stall_ms, c.period_ns()), (100.0, 20_000_000));
        let b = DaemonConfig::from_json(
            r#"{"model": "m", "overlap": "blend", "blend_weights": [0.25, 0.5, 0.75]}"#,
        )
        .unwrap();
        assert_eq!(b.overlap, Overlap::Blend(vec![0.25, 0.5, 0.75]));
        let e = DaemonConfig::from_json(r#"{"model": "m", "overlap": "ensemble"}"#).unwrap();
        assert_eq!(e.overlap, Overlap::Ensemble(0.01));
        let e = DaemonConfig::from_json(
            r#"{"model": "m", "overlap": "ensemble", "ensemble_decay": -0.5}"#,
        )
        .unwrap();
        assert_eq!(e.overlap, Overlap::Ensemble(-0.5));
        let arms = r#"{"model": "m", "arms": [{"can": "can0", "min": [0,0,0,0,0,0,0], "max": [1,1,1,1,1,1,1]}, {"simulated": true}]}"#;
        let a = DaemonConfig::from_json(arms).unwrap();
        assert_eq!(a.arms[0].output, ArmOutput::Can("can0".into()));
        assert_eq!(a.arms[0].limits.max[3], 1.0);
        assert_eq!(a.arms[1].output, ArmOutput::Simulated);
        let rt = DaemonConfig::from_json(
            r#"{"model": "m", "control_cpu": 1, "control_priority": 80, "rt_strict": true,
                "compute_cpus": [0, 1], "compute_nice": -5}"#,
        )
        .unwrap();
        assert_eq!(
            (
                rt.control_cpu,
                rt.control_priority,
                rt.rt_strict,
                rt.compute_nice
            ),
            (Some(1), Some(80), true, Some(-5))
        );
        assert_eq!(rt.compute_cpus, Some(vec![0, 1]));
        assert_eq!((c.drafter, c.max_draft), (Drafter::Off, 16));
        let sp =
            DaemonConfig::from_json(r#"{"model": "m", "drafter": "previous", "max_draft": 8}"#)
                .unwrap();
        assert_eq!((sp.drafter, sp.max_draft), (Drafter::PreviousAnswer, 8));
        assert!(
            c.draft_fallback && sp.draft_fallback,
            "on unless switched off"
        );
        let measure = DaemonConfig::from_json(
            r#"{"model": "m", "drafter": "jacobi", "draft_fallback": false}"#,
        )
        .unwrap();
        assert!(!measure.draft_fallback);
        for bad in [
            r#"{"model": "m", "drafter": "motion-velocity"}"#,
            r#"{"model": "m", "max_draft": 1}"#,
            r#"{"model": "m", "max_draft": 65}"#,
        ] {
            DaemonConfig::from_json(bad).expect_err(bad);
        }
    }

    #[test]
    fn every_mistake_is_an_error_naming_its_key() {
        for (json, key) in [
            (r#"{}"#, "model"),
            (r#"{"model": "m", "contrl_hz": 50}"#, "contrl_hz"),
            (r#"{"model": "m", "rt_strict": 1}"#, "rt_strict"),
            (r#"{"model": "m", "mlock": "true"}"#, "mlock"),
            (r#"{"model": "m", "amx": "yes"}"#, "amx"),
            (r#"{"model": "m", "prefix": 5}"#, "prefix"),
            (r#"{"model": "m", "prefix": ""}"#, "prefix"),
            (r#"{"model": "m", "control_hz": -1}"#, "control_hz"),
            (r#"{"model": "m", "control_hz": 2e9}"#, "control_hz"),
            (r#"{"model": "m", "control_hz": 1e-9}"#, "control_hz"),
            (r#"{"model": "m", "threads": 100000}"#, "threads"),
            (r#"{"model": "m", "threads": 0}"#, "threads"),
            (r#"{"model": "m", "frame_width": 1920}"#, "frame_width"),
            (r#"{"model": "m", "frame_height": 0}"#, "frame_height"),
            (r#"{"model": "m", "deadline_ms": 0}"#, "deadline_ms"),
            (r#"{"model": "m", "stall_ms": 1}"#, "stall_ms"),
            (r#"{"model": "m", "overlap": "blend"}"#, "overlap"),
            (r#"{"model": "m", "overlap": "mix"}"#, "overlap"),
            (r#"{"model": "m", "blend_weights": [0.5]}"#, "blend_weights"),
            (
                r#"{"model": "m", "overlap": "blend", "blend_weights": [2]}"#,
                "blend_weights",
            ),
            (
                r#"{"model": "m", "overlap": "ensemble", "blend_weights": [0.5]}"#,
                "blend_weights",
            ),
            (r#"{"model": "m", "ensemble_decay": 0.1}"#, "ensemble_decay"),
            (
                r#"{"model": "m", "overlap": "ensemble", "ensemble_decay": 11}"#,
                "ensemble_decay",
            ),
            (
                r#"{"model": "m", "overlap": "ensemble", "ensemble_decay": "a"}"#,
                "ensemble_decay",
            ),
            (
                r#"{"model": "m", "control_priority": 0}"#,
                "control_priority",
            ),
            (r#"{"model": "m", "compute_cpus": []}"#, "compute_cpus"),
            (r#"{"model": "m", "compute_nice": 40}"#, "compute_nice"),
            (r#"{"model": "m", "control_cpu": -1}"#, "control_cpu"),
            (r#"{"model": "m", "arms": [{"simulated": true}]}"#, "arms"),
            (
                r#"{"model": "m", "arms": [{"cann": "can0"}, {"simulated": true}]}"#,
                "arms[0]",
            ),
            (
                r#"{"model": "m", "arms": [{}, {"simulated": true}]}"#,
                "arms[0]",
            ),
            (
                r#"{"model": "m", "arms": [{"can": "can0", "simulated": true}, {"simulated": true}]}"#,
                "arms[0]",
            ),
            (
                r#"{"model": "m", "arms": [{"can": "can0", "max_step": [1,1,1,1,1,1,1]}, {"simulated": true}]}"#,
                "arms[0]",
            ),
            (
                r#"{"model": "m", "arms": [{"can": "can0", "min": [5,0,0,0,0,0,0]}, {"simulated": true}]}"#,
                "arms[0]",
            ),
            (
                r#"{"model": "m", "arms": [{"can": "can0", "min": [0,0]}, {"simulated": true}]}"#,
                "arms[0].min",
            ),
            (
                r#"{"model": "m", "arms": [{"can_fd": 7}, {"can_fd": 7}]}"#,
                "arms[1].can_fd",
            ),
        ] {
            let e = err(json);
            assert!(e.contains(key), "{json}: {e:?} does not name {key}");
        }
    }

    /// The shipped example configs: every one parses, and the robot one drives two CAN arms.
    #[test]
    fn example_configs_parse() {
        let piper =
            DaemonConfig::from_json(include_str!("../../../examples/config/piper-two-arms.json"))
                .expect("piper-two-arms.json");
        let outputs: Vec<_> = piper.arms.iter().map(|a| a.output.clone()).collect();
        assert_eq!(
            outputs,
            [ArmOutput::Can("can0".into()), ArmOutput::Can("can1".into())]
        );
        assert!(piper.rt_strict && piper.control_priority.is_some());
        let sim = DaemonConfig::from_json(include_str!("../../../examples/config/simulated.json"))
            .expect("simulated.json");
        assert!(sim.arms.iter().all(|a| a.output == ArmOutput::Simulated));
    }

    /// The README's config table names every key the parser accepts, as `key`.
    #[test]
    fn readme_documents_every_key() {
        let readme = include_str!("../../../README.md");
        let missing: Vec<_> = KEYS
            .iter()
            .chain(ARM_KEYS)
            .filter(|k| {
                !readme.contains(&format!("`{k}`")) && !readme.contains(&format!("`\"{k}\""))
            })
            .collect();
        assert!(missing.is_empty(), "README does not name {missing:?}");
    }

    #[test]
    fn keys_list_matches_the_parser() {
        // Each listed key is accepted, and an unlisted one is refused.
        for k in KEYS.iter().filter(|k| **k != "model") {
            let e =
                DaemonConfig::from_json(&format!(r#"{{"model": "m", "{k}": {{}}}}"#)).expect_err(k);
            assert!(!e.contains("unknown field"), "{k}: {e}");
        }
        for k in ARM_KEYS {
            let e = DaemonConfig::from_json(&format!(
                r#"{{"model": "m", "arms": [{{"{k}": {{}}}}, {{"simulated": true}}]}}"#
            ))
            .expect_err(k);
            assert!(!e.contains("unknown field"), "{k}: {e}");
        }
    }
}
