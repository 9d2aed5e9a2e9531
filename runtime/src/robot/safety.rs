//! The safety filter between the policy and the robot, per arm and tick: it clamps each
//! target to the configured joint limits, limits each joint's speed in units per second
//! of wall time, and holds the last safe target (streams nothing new) when a value is
//! NaN, the arm's position is not known, or the control loop says so (late inference, a
//! stale observation, a stall); an e-stop latches until reset. Safety lives here, in the
//! daemon, not only in the robot's firmware.
//!
//! The speed limit is per second, not per tick: a step may move a joint by at most
//! `max_speed · min(dt, period)`, where `dt` is the wall time since the last streamed
//! target (or since the seed) and `period` the nominal control period. So ticks that come
//! back to back after a stall cannot add up to a jump, and a long hold does not bank
//! travel for one big step afterwards.

use super::ARM_DOF;

/// Limits of one arm: per joint `[min, max]` (rad; the gripper in normalised opening) and
/// the largest speed of a target per joint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmLimits {
    /// Lowest allowed target per joint.
    pub min: [f32; ARM_DOF],
    /// Highest allowed target per joint.
    pub max: [f32; ARM_DOF],
    /// Largest rate of change of a target per joint, units per second of wall time (rad/s;
    /// the gripper in openings per second).
    pub max_speed: [f32; ARM_DOF],
}

impl ArmLimits {
    /// AgileX Piper's joint limits (SPEC §4), gripper 0..1, and speeds of at most 2.5 rad/s
    /// per joint and 5 gripper ranges per second (0.05 rad and 0.1 per tick at 50 Hz).
    // The datasheet's limits are 3.14 rad, not π: keep its numbers.
    #[allow(clippy::approx_constant)]
    pub fn piper() -> Self {
        ArmLimits {
            min: [-2.618, 0.0, -2.967, -1.832, -1.22, -3.14, 0.0],
            max: [2.618, 3.14, 0.0, 1.832, 1.22, 3.14, 1.0],
            max_speed: [2.5, 2.5, 2.5, 2.5, 2.5, 2.5, 5.0],
        }
    }

    /// Checks the limits are ordered, finite and the speeds positive.
    pub fn validate(&self) -> Result<(), String> {
        for j in 0..ARM_DOF {
            let (lo, hi, s) = (self.min[j], self.max[j], self.max_speed[j]);
            if !(lo.is_finite() && hi.is_finite() && s.is_finite()) || lo > hi || s <= 0.0 {
                return Err(format!(
                    "joint {j}: limits [{lo}, {hi}], speed {s}/s are not valid"
                ));
            }
        }
        Ok(())
    }
}

/// Why a tick streamed nothing new; defined beside the health message that carries it.
pub use m2tok_client::codes::HoldReason;

/// What one tick decided.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TickOutcome {
    /// Stream this target; `clamped` tells whether limits or the speed limit changed it.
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
    period_ns: u64,
    /// The last safe target and when it was streamed (or seeded), ns `CLOCK_MONOTONIC`.
    last: Option<([f32; ARM_DOF], u64)>,
    estop: bool,
}

impl SafetyFilter {
    /// A filter with these limits for a control loop of `period_ns` (ns). It streams
    /// nothing until it is seeded with the arm's measured position ([`SafetyFilter::seed`]),
    /// so even the first command is speed-limited from where the arm is.
    pub fn new(limits: ArmLimits, period_ns: u64) -> Self {
        SafetyFilter {
            limits,
            period_ns: period_ns.max(1),
            last: None,
            estop: false,
        }
    }

    /// Starts from the measured position at `now_ns`; returns false (and stays unseeded)
    /// if a value is not finite.
    pub fn seed(&mut self, measured: &[f32; ARM_DOF], now_ns: u64) -> bool {
        if !measured.iter().all(|v| v.is_finite()) {
            return false;
        }
        let mut m = *measured;
        for (j, v) in m.iter_mut().enumerate() {
            *v = v.clamp(self.limits.min[j], self.limits.max[j]);
        }
        self.last = Some((m, now_ns));
        true
    }

    /// Forgets the position (feedback lost: the arm may have been moved); the filter holds
    /// until seeded again.
    pub fn unseed(&mut self) {
        self.last = None;
    }

    /// Whether the filter knows where the arm is.
    pub fn is_seeded(&self) -> bool {
        self.last.is_some()
    }

    /// The last safe target, if any.
    pub fn last(&self) -> Option<[f32; ARM_DOF]> {
        self.last.map(|(t, _)| t)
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

    /// Decides one tick at `now_ns` for `target`; `hold` is the control loop's own reason
    /// to hold (late, stale, stall, no chunk), if any.
    pub fn tick(
        &mut self,
        target: &[f32; ARM_DOF],
        hold: Option<HoldReason>,
        now_ns: u64,
    ) -> TickOutcome {
        if self.estop {
            return TickOutcome::Hold(HoldReason::EStop);
        }
        let Some((prev, prev_ns)) = self.last else {
            return TickOutcome::Hold(HoldReason::NoFeedback);
        };
        if let Some(r) = hold {
            return TickOutcome::Hold(r);
        }
        if target.iter().any(|v| !v.is_finite()) {
            return TickOutcome::Hold(HoldReason::NonFinite);
        }
        // A clock that went backwards (it cannot on CLOCK_MONOTONIC) allows no motion.
        let dt_s = now_ns.saturating_sub(prev_ns).min(self.period_ns) as f32 * 1e-9;
        let mut out = *target;
        let mut clamped = false;
        for j in 0..ARM_DOF {
            let s = self.limits.max_speed[j] * dt_s;
            let v = out[j]
                .clamp(self.limits.min[j], self.limits.max[j])
                .clamp(prev[j] - s, prev[j] + s);
            clamped |= v != out[j];
            out[j] = v;
        }
        self.last = Some((out, now_ns));
        TickOutcome::Stream {
            target: out,
            clamped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 20_000_000; // 50 Hz

    fn stream(o: TickOutcome) -> [f32; ARM_DOF] {
        match o {
            TickOutcome::Stream { target, .. } => target,
            h => panic!("expected a stream, got {h:?}"),
        }
    }

    #[test]
    fn unseeded_filter_never_streams() {
        let mut f = SafetyFilter::new(ArmLimits::piper(), P);
        assert_eq!(
            f.tick(&[0.0; 7], None, P),
            TickOutcome::Hold(HoldReason::NoFeedback)
        );
        assert!(!f.seed(&[f32::NAN; 7], 0));
        assert!(!f.is_seeded());
    }

    #[test]
    fn clamps_to_limits_and_limits_speed_from_the_seed() {
        let mut f = SafetyFilter::new(ArmLimits::piper(), P);
        assert!(f.seed(&[2.6, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], 0));
        let t = stream(f.tick(&[9.0, -1.0, 0.5, 0.0, 0.0, 0.0, 2.0], None, P));
        assert_eq!(t, [2.618, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let t = stream(f.tick(&[0.0; 7], None, 2 * P));
        assert!((t[0] - (2.618 - 0.05)).abs() < 1e-6 && (t[6] - 0.9).abs() < 1e-6);
    }

    #[test]
    fn speed_holds_per_second_whatever_the_tick_spacing() {
        // Ticks back to back (a burst after a stall) move in proportion to their spacing,
        // and a long gap allows no more than one period's travel.
        let mut f = SafetyFilter::new(ArmLimits::piper(), P);
        f.seed(&[0.0; 7], 0);
        let far = [2.0, 2.0, -2.0, 1.5, 1.0, 3.0, 1.0];
        let mut now = 10 * P; // a 10-period gap since the seed
        let t = stream(f.tick(&far, None, now));
        assert!((t[0] - 0.05).abs() < 1e-6, "{t:?}");
        for _ in 0..150 {
            now += 10_000; // 10 µs apart
            f.tick(&far, None, now);
        }
        let t = f.last().unwrap();
        let allowed = 0.05 + 2.5 * 150.0 * 10e-6;
        assert!((t[0] - allowed).abs() < 1e-4, "{} vs {allowed}", t[0]);
    }

    #[test]
    fn holds_on_nan_loop_reasons_and_estop() {
        let mut f = SafetyFilter::new(ArmLimits::piper(), P);
        let good = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5];
        f.seed(&good, 0);
        let mut bad = good;
        bad[3] = f32::NAN;
        assert_eq!(
            f.tick(&bad, None, P),
            TickOutcome::Hold(HoldReason::NonFinite)
        );
        for r in [HoldReason::Late, HoldReason::Stale, HoldReason::Stall] {
            assert_eq!(f.tick(&good, Some(r), P), TickOutcome::Hold(r));
        }
        f.estop();
        assert_eq!(f.tick(&good, None, P), TickOutcome::Hold(HoldReason::EStop));
        f.reset_estop();
        assert!(matches!(
            f.tick(&good, None, 2 * P),
            TickOutcome::Stream { clamped: false, .. }
        ));
        assert_eq!(f.last(), Some(good));
        f.unseed();
        assert_eq!(
            f.tick(&good, None, 3 * P),
            TickOutcome::Hold(HoldReason::NoFeedback)
        );
    }
}
