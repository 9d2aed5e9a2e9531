//! The daemon's configuration file (JSON): model, service prefix, control rate, frame
//! size, timing limits, chunk overlap policy and the arms.

use crate::robot::ArmLimits;
use serde_json::Value as Json;
use std::path::PathBuf;

/// How the next chunk takes over from the one playing.
#[derive(Clone, Debug, PartialEq)]
pub enum Overlap {
    /// Switch at once, skipping the new chunk's steps that lie in the past.
    Switch,
    /// Blend the overlapping steps: step `i` of the overlap is `w[i]·new + (1 − w[i])·old`.
    Blend(Vec<f32>),
}

/// One arm's output.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmConfig {
    /// SocketCAN interface (`can0`), or `None` for no hardware output (simulated robot).
    pub iface: Option<String>,
    /// Joint limits and per-tick step limits.
    pub limits: ArmLimits,
}

/// Everything `m2tokd` needs.
#[derive(Clone, Debug, PartialEq)]
pub struct DaemonConfig {
    /// Model file.
    pub model: PathBuf,
    /// Service-name prefix (`m2tok` → `m2tok/observation`, `m2tok/chunk`, `m2tok/health`).
    pub prefix: String,
    /// Control ticks per second.
    pub control_hz: f64,
    /// Camera frame size, pixels.
    pub frame_width: usize,
    /// See `frame_width`.
    pub frame_height: usize,
    /// Compute threads of the policy.
    pub threads: usize,
    /// AMX BF16 for prefill-sized products.
    pub amx: bool,
    /// With AMX, lay the product weights out as AMX tiles at load (~2 bytes per weight
    /// more memory, faster vision and prefill; see `PolicyOptions::pack_amx_weights`).
    pub amx_pack: bool,
    /// int8 activations for decode products with Q8_0/Q4_0 weights (AVX-512 VNNI; on by
    /// default, not exact, see `PolicyOptions::int8_activations`).
    pub int8: bool,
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
    /// A chunk older than this (since its observation's capture) is late: hold.
    pub deadline_ms: f64,
    /// An observation older than this when it arrives is stale: hold.
    pub stale_ms: f64,
    /// Chunk overlap policy.
    pub overlap: Overlap,
    /// Arms, left first.
    pub arms: Vec<ArmConfig>,
}

fn bad(msg: impl Into<String>) -> String {
    format!("config: {}", msg.into())
}

fn limits_from(j: &Json) -> Result<ArmLimits, String> {
    let mut l = ArmLimits::piper();
    let arr = |k: &str, dst: &mut [f32; 7]| -> Result<(), String> {
        if let Some(v) = j.get(k) {
            let a = v
                .as_array()
                .filter(|a| a.len() == 7)
                .ok_or_else(|| bad(format!("{k} must list 7 numbers")))?;
            for (d, x) in dst.iter_mut().zip(a) {
                *d = x
                    .as_f64()
                    .ok_or_else(|| bad(format!("{k}: not a number")))? as f32;
            }
        }
        Ok(())
    };
    arr("min", &mut l.min)?;
    arr("max", &mut l.max)?;
    arr("max_step", &mut l.max_step)?;
    l.validate().map_err(bad)?;
    Ok(l)
}

impl DaemonConfig {
    /// Parses the JSON text of a config file; every field but `model` has a default.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let j: Json = serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        let num = |k: &str, d: f64| -> Result<f64, String> {
            match j.get(k) {
                None => Ok(d),
                Some(v) => v
                    .as_f64()
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .ok_or_else(|| bad(format!("{k} must be a positive number"))),
            }
        };
        let opt_int = |k: &str, lo: i64, hi: i64| -> Result<Option<i64>, String> {
            match j.get(k) {
                None | Some(Json::Null) => Ok(None),
                Some(v) => v
                    .as_i64()
                    .filter(|x| (lo..=hi).contains(x))
                    .map(Some)
                    .ok_or_else(|| bad(format!("{k} must be an integer in {lo}..={hi}"))),
            }
        };
        let model = j["model"]
            .as_str()
            .ok_or_else(|| bad("model (path) is required"))?;
        let overlap = match j
            .get("overlap")
            .and_then(|v| v.as_str())
            .unwrap_or("switch")
        {
            "switch" => Overlap::Switch,
            "blend" => {
                let w: Vec<f32> = j["blend_weights"]
                    .as_array()
                    .ok_or_else(|| bad("overlap \"blend\" needs blend_weights"))?
                    .iter()
                    .map(|x| {
                        x.as_f64()
                            .map(|v| v as f32)
                            .filter(|v| (0.0..=1.0).contains(v))
                    })
                    .collect::<Option<_>>()
                    .ok_or_else(|| bad("blend_weights must be numbers in [0, 1]"))?;
                if w.is_empty() || w.len() > 8 {
                    return Err(bad("blend_weights needs 1..=8 weights"));
                }
                Overlap::Blend(w)
            }
            o => return Err(bad(format!("overlap {o:?} is not switch or blend"))),
        };
        let arms = match j.get("arms") {
            None => vec![
                ArmConfig {
                    iface: None,
                    limits: ArmLimits::piper(),
                },
                ArmConfig {
                    iface: None,
                    limits: ArmLimits::piper(),
                },
            ],
            Some(a) => {
                let a = a
                    .as_array()
                    .filter(|a| a.len() == 2)
                    .ok_or_else(|| bad("arms must list 2 arms (left, right)"))?;
                a.iter()
                    .map(|x| {
                        Ok(ArmConfig {
                            iface: x.get("can").and_then(|v| v.as_str()).map(str::to_string),
                            limits: limits_from(x)?,
                        })
                    })
                    .collect::<Result<_, String>>()?
            }
        };
        let c = DaemonConfig {
            model: PathBuf::from(model),
            prefix: j
                .get("prefix")
                .and_then(|v| v.as_str())
                .unwrap_or("m2tok")
                .to_string(),
            control_hz: num("control_hz", 50.0)?,
            frame_width: num("frame_width", 640.0)? as usize,
            frame_height: num("frame_height", 480.0)? as usize,
            threads: num("threads", 2.0)? as usize,
            amx: j.get("amx").and_then(|v| v.as_bool()).unwrap_or(true),
            amx_pack: j.get("amx_pack").and_then(|v| v.as_bool()).unwrap_or(true),
            int8: j.get("int8").and_then(|v| v.as_bool()).unwrap_or(true),
            mlock: j.get("mlock").and_then(|v| v.as_bool()).unwrap_or(false),
            control_cpu: opt_int("control_cpu", 0, 4095)?.map(|v| v as usize),
            control_priority: opt_int("control_priority", 1, 99)?.map(|v| v as i32),
            compute_cpus: match j.get("compute_cpus") {
                None | Some(Json::Null) => None,
                Some(v) => Some(
                    v.as_array()
                        .filter(|a| !a.is_empty())
                        .and_then(|a| {
                            a.iter()
                                .map(|c| c.as_u64().filter(|c| *c < 4096).map(|c| c as usize))
                                .collect::<Option<Vec<_>>>()
                        })
                        .ok_or_else(|| bad("compute_cpus must list CPU numbers"))?,
                ),
            },
            compute_nice: opt_int("compute_nice", -20, 19)?.map(|v| v as i32),
            rt_strict: j
                .get("rt_strict")
                .and_then(|v| v.as_bool())
                .unwrap_or(false),
            deadline_ms: num("deadline_ms", 1000.0)?,
            stale_ms: num("stale_ms", 500.0)?,
            overlap,
            arms,
        };
        if c.frame_width > m2tok_client::msg::MAX_FRAME_WIDTH
            || c.frame_height > m2tok_client::msg::MAX_FRAME_HEIGHT
        {
            return Err(bad("frame size exceeds the message's maximum (640 × 480)"));
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_errors() {
        let c = DaemonConfig::from_json(r#"{"model": "m.gguf"}"#).unwrap();
        assert_eq!(
            (c.control_hz, c.prefix.as_str(), c.overlap.clone()),
            (50.0, "m2tok", Overlap::Switch)
        );
        assert_eq!(c.arms.len(), 2);
        assert!(DaemonConfig::from_json("{}").is_err());
        assert!(DaemonConfig::from_json(r#"{"model": "m", "control_hz": -1}"#).is_err());
        assert!(DaemonConfig::from_json(r#"{"model": "m", "overlap": "blend"}"#).is_err());
        let b = DaemonConfig::from_json(
            r#"{"model": "m", "overlap": "blend", "blend_weights": [0.25, 0.5, 0.75]}"#,
        )
        .unwrap();
        assert_eq!(b.overlap, Overlap::Blend(vec![0.25, 0.5, 0.75]));
        assert!(DaemonConfig::from_json(r#"{"model": "m", "frame_width": 1920}"#).is_err());
        let arms = r#"{"model": "m", "arms": [{"can": "can0", "min": [0,0,0,0,0,0,0], "max": [1,1,1,1,1,1,1]}, {}]}"#;
        let a = DaemonConfig::from_json(arms).unwrap();
        assert_eq!(a.arms[0].iface.as_deref(), Some("can0"));
        assert_eq!(a.arms[0].limits.max[3], 1.0);
        let rt = DaemonConfig::from_json(
            r#"{"model": "m", "control_cpu": 1, "control_priority": 80, "rt_strict": true}"#,
        )
        .unwrap();
        assert_eq!(
            (rt.control_cpu, rt.control_priority, rt.rt_strict),
            (Some(1), Some(80), true)
        );
        assert_eq!(
            (c.control_cpu, c.control_priority, c.rt_strict),
            (None, None, false)
        );
        assert!(DaemonConfig::from_json(r#"{"model": "m", "control_priority": 0}"#).is_err());
        let c = DaemonConfig::from_json(
            r#"{"model": "m", "compute_cpus": [0, 1], "compute_nice": -5}"#,
        )
        .unwrap();
        assert_eq!(
            (c.compute_cpus, c.compute_nice),
            (Some(vec![0, 1]), Some(-5))
        );
        assert!(DaemonConfig::from_json(r#"{"model": "m", "compute_cpus": []}"#).is_err());
        assert!(DaemonConfig::from_json(r#"{"model": "m", "compute_nice": 40}"#).is_err());
        assert!(DaemonConfig::from_json(r#"{"model": "m", "control_cpu": -1}"#).is_err());
    }
}
