//! The safety filter between the policy and the robot, per arm and tick: it clamps each
//! target to the configured joint limits, limits the change per tick, and holds the last
//! safe target (streams nothing new) when a value is NaN, inference is late past its
//! deadline, or the observation is stale; an e-stop latches until reset. Safety lives
//! here, in the daemon, not only in the robot's firmware.

use super::ARM_DOF;

/// Limits of one arm: per joint `[min, max]` (rad; the gripper in normalised opening) and
/// the largest change of a target per control tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmLimits {
    /// Lowest allowed target per joint.
    pub min: [f32; ARM_DOF],
    /// Highest allowed target per joint.
    pub max: [f32; ARM_DOF],
    /// Largest |target − previous target| per tick per joint.
    pub max_step: [f32; ARM_DOF],
}

impl ArmLimits {
    /// AgileX Piper's joint limits (SPEC §4), gripper 0..1, and steps of at most
    /// 0.05 rad (2.5 rad/s at 50 Hz) and 0.1 of the gripper range per tick.
    // The datasheet's limits are 3.14 rad, not π: keep its numbers.
    #[allow(clippy::approx_constant)]
    pub fn piper() -> Self {
        ArmLimits {
            min: [-2.618, 0.0, -2.967, -1.832, -1.22, -3.14, 0.0],
            max: [2.618, 3.14, 0.0, 1.832, 1.22, 3.14, 1.0],
            max_step: [0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.1],
        }
    }

    /// Checks the limits are ordered, finite and the steps positive.
    pub fn validate(&self) -> Result<(), String> {
        for j in 0..ARM_DOF {
            let (lo, hi, s) = (self.min[j], self.max[j], self.max_step[j]);
            if !(lo.is_finite() && hi.is_finite() && s.is_finite()) || lo > hi || s <= 0.0 {
                return Err(format!(
                    "joint {j}: limits [{lo}, {hi}], step {s} are not valid"
                ));
            }
        }
        Ok(())
    }
}

/// Why a tick streamed nothing new.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HoldReason {
    /// No target has been accepted yet (nothing safe to stream).
    NoTarget,
    /// A target value was NaN or infinite.
    NonFinite,
    /// Inference is late past its deadline.
    Late,
    /// The observation behind the chunk is too old.
    Stale,
    /// The e-stop is latched.
    EStop,
}

/// What one tick decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TickOutcome {
    /// Stream this target; `clamped` tells whether limits or the step limit changed it.
    Stream {
        /// The safe target.
        target: [f32; ARM_DOF],
        /// Whether the requested target was altered.
        clamped: bool,
    },
    /// Stream nothing new; the arm keeps the last safe target.
    Hold(HoldReason),
}

/// Per-arm filter state.
#[derive(Clone, Debug)]
pub struct SafetyFilter {
    limits: ArmLimits,
    last: Option<[f32; ARM_DOF]>,
    estop: bool,
}

impl SafetyFilter {
    /// A filter with these limits; the first target is only clamped (there is no
    /// previous one), or seeded from measured joints with [`SafetyFilter::seed`].
    pub fn new(limits: ArmLimits) -> Self {
        SafetyFilter {
            limits,
            last: None,
            estop: false,
        }
    }

    /// Starts from the measured position, so the first command's step is limited too.
    pub fn seed(&mut self, measured: &[f32; ARM_DOF]) {
        if measured.iter().all(|v| v.is_finite()) {
            let mut m = *measured;
            for (j, v) in m.iter_mut().enumerate() {
                *v = v.clamp(self.limits.min[j], self.limits.max[j]);
            }
            self.last = Some(m);
        }
    }

    /// The last safe target, if any.
    pub fn last(&self) -> Option<[f32; ARM_DOF]> {
        self.last
    }

    /// Latches the e-stop: every tick holds until [`SafetyFilter::reset_estop`].
    pub fn estop(&mut self) {
        self.estop = true;
    }

    /// Clears the e-stop (an explicit operator action).
    pub fn reset_estop(&mut self) {
        self.estop = false;
    }

    /// Whether the e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.estop
    }

    /// Decides one tick for `target`, given whether inference is late and whether the
    /// observation is stale.
    pub fn tick(&mut self, target: &[f32; ARM_DOF], late: bool, stale: bool) -> TickOutcome {
        if self.estop {
            return TickOutcome::Hold(HoldReason::EStop);
        }
        if target.iter().any(|v| !v.is_finite()) {
            return TickOutcome::Hold(HoldReason::NonFinite);
        }
        if late {
            return TickOutcome::Hold(HoldReason::Late);
        }
        if stale {
            return TickOutcome::Hold(HoldReason::Stale);
        }
        let mut out = *target;
        let mut clamped = false;
        for j in 0..ARM_DOF {
            let mut v = out[j].clamp(self.limits.min[j], self.limits.max[j]);
            if let Some(prev) = self.last {
                let s = self.limits.max_step[j];
                v = v.clamp(prev[j] - s, prev[j] + s);
            }
            clamped |= v != out[j];
            out[j] = v;
        }
        self.last = Some(out);
        TickOutcome::Stream {
            target: out,
            clamped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamps_to_limits_and_limits_the_step() {
        let mut f = SafetyFilter::new(ArmLimits::piper());
        let TickOutcome::Stream { target, clamped } =
            f.tick(&[9.0, -1.0, 0.5, 0.0, 0.0, 0.0, 2.0], false, false)
        else {
            panic!("must stream")
        };
        assert!(clamped);
        assert_eq!(target, [2.618, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let TickOutcome::Stream { target, .. } = f.tick(&[0.0; 7], false, false) else {
            panic!("must stream")
        };
        assert!((target[0] - (2.618 - 0.05)).abs() < 1e-6 && (target[6] - 0.9).abs() < 1e-6);
    }

    #[test]
    fn holds_on_nan_late_stale_and_estop() {
        let mut f = SafetyFilter::new(ArmLimits::piper());
        f.seed(&[0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5]);
        let mut bad = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5];
        bad[3] = f32::NAN;
        assert_eq!(
            f.tick(&bad, false, false),
            TickOutcome::Hold(HoldReason::NonFinite)
        );
        let good = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5];
        assert_eq!(
            f.tick(&good, true, false),
            TickOutcome::Hold(HoldReason::Late)
        );
        assert_eq!(
            f.tick(&good, false, true),
            TickOutcome::Hold(HoldReason::Stale)
        );
        f.estop();
        assert_eq!(
            f.tick(&good, false, false),
            TickOutcome::Hold(HoldReason::EStop)
        );
        f.reset_estop();
        assert!(matches!(
            f.tick(&good, false, false),
            TickOutcome::Stream { clamped: false, .. }
        ));
        assert_eq!(f.last(), Some(good));
    }
}
