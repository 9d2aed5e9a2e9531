//! AgileX Piper over SocketCAN: the frames the daemon sends and reads, one interface per arm.
//!
//! Sent (classic 8-byte frames, standard ids):
//! - `0x471` motor enable/disable: `[0x07 (all motors), 0x02 enable | 0x01 disable]`;
//! - `0x151` motion-control mode: `[0x01 CAN command, 0x01 MOVE J, speed %, 0x00 position
//!   mode, 0, 0]`;
//! - `0x155`, `0x156`, `0x157` joint targets J1+J2, J3+J4, J5+J6: big-endian `i32` pairs
//!   in 0.001°;
//! - `0x159` gripper: big-endian `i32` opening in 0.001 mm, `u16` effort in 0.001 N·m,
//!   `0x01` enable, `0x00`;
//! - `0x150` e-stop: `[0x01]` stops, `[0x02]` resumes.
//!
//! Read: `0x2A1` arm status (control mode, arm status, mode, teach, motion, trajectory,
//! error code), `0x2A5`–`0x2A7` measured joints (same encoding as the targets), `0x2A8`
//! measured gripper (opening, effort, status).
//!
//! Commands go out only after the [`SafetyFilter`], which is seeded from the measured
//! joints: an arm is never commanded before its feedback (all of `0x2A5`–`0x2A8`) has
//! arrived, nor after it has been silent for the feedback timeout (it is re-seeded when
//! feedback returns, since the arm may have been moved). A bus that fails (interface
//! down, the peer gone) makes every call return [`RobotError::Bus`] and the arm holds what
//! it last received. Sending allocates nothing.

use super::ARM_DOF;
use super::safety::{ArmLimits, HoldReason, SafetyFilter, TickOutcome};
use socketcan::{CanFrame, CanSocket, EmbeddedFrame, Frame, Socket, StandardId};
use std::sync::Arc;

/// Frame ids.
pub mod id {
    /// E-stop / resume.
    pub const ESTOP: u16 = 0x150;
    /// Motion-control mode.
    pub const MODE: u16 = 0x151;
    /// J1, J2 targets.
    pub const JOINT_12: u16 = 0x155;
    /// J3, J4 targets.
    pub const JOINT_34: u16 = 0x156;
    /// J5, J6 targets.
    pub const JOINT_56: u16 = 0x157;
    /// Gripper target.
    pub const GRIPPER: u16 = 0x159;
    /// Motor enable / disable.
    pub const ENABLE: u16 = 0x471;
    /// Arm status feedback.
    pub const STATUS: u16 = 0x2A1;
    /// J1, J2 feedback.
    pub const FB_12: u16 = 0x2A5;
    /// J3, J4 feedback.
    pub const FB_34: u16 = 0x2A6;
    /// J5, J6 feedback.
    pub const FB_56: u16 = 0x2A7;
    /// Gripper feedback.
    pub const FB_GRIPPER: u16 = 0x2A8;
}

/// Errors of the robot output.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The CAN bus failed (interface down, peer gone); nothing was sent.
    #[error("CAN bus {iface}: {source}")]
    Bus {
        /// Interface name (shared, so reporting an error allocates nothing).
        iface: Arc<str>,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The interface's transmit queue is full (a transient condition: the frame was not
    /// sent; the next tick sends fresh targets).
    #[error("CAN bus {iface}: transmit queue full, frame dropped")]
    TxFull {
        /// Interface name.
        iface: Arc<str>,
    },
    /// A configuration value is unusable.
    #[error("robot config: {0}")]
    Config(String),
}

/// Radians → Piper's 0.001° units (rounded, saturated).
pub fn rad_to_mdeg(r: f32) -> i32 {
    let v = (r as f64).to_degrees() * 1000.0;
    v.round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// Piper's 0.001° units → radians.
pub fn mdeg_to_rad(v: i32) -> f32 {
    (v as f64 / 1000.0).to_radians() as f32
}

fn frame(id: u16, data: &[u8; 8]) -> CanFrame {
    // Ids above are all < 0x800 and data is 8 bytes, so construction cannot fail; the
    // fallback only keeps this total.
    StandardId::new(id)
        .and_then(|s| CanFrame::new(s, data))
        .unwrap_or_else(|| CanFrame::new(StandardId::ZERO, &[0; 8]).expect("an empty frame"))
}

fn pair(a: i32, b: i32) -> [u8; 8] {
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&a.to_be_bytes());
    d[4..].copy_from_slice(&b.to_be_bytes());
    d
}

/// The joint-target frames of one safe target: 0x155, 0x156, 0x157, 0x159.
pub fn target_frames(t: &[f32; ARM_DOF], gripper_max_mm: f32, effort_mnm: u16) -> [CanFrame; 4] {
    let m = |j: usize| rad_to_mdeg(t[j]);
    let mut g = [0u8; 8];
    let um = (t[6].clamp(0.0, 1.0) as f64 * gripper_max_mm as f64 * 1000.0).round() as i32;
    g[..4].copy_from_slice(&um.to_be_bytes());
    g[4..6].copy_from_slice(&effort_mnm.to_be_bytes());
    g[6] = 0x01;
    [
        frame(id::JOINT_12, &pair(m(0), m(1))),
        frame(id::JOINT_34, &pair(m(2), m(3))),
        frame(id::JOINT_56, &pair(m(4), m(5))),
        frame(id::GRIPPER, &g),
    ]
}

/// The arm's state as its feedback frames last reported it.
#[derive(Clone, Copy, Debug, Default)]
pub struct PiperFeedback {
    /// Measured joints (rad).
    pub joints: [f32; 6],
    /// Measured gripper opening (mm).
    pub gripper_mm: f32,
    /// Arm status byte of 0x2A1 (0 = normal).
    pub arm_status: u8,
    /// Error code of 0x2A1.
    pub error_code: u16,
    /// Feedback frames decoded so far.
    pub frames: u64,
    /// When the last position frame arrived, ns `CLOCK_MONOTONIC` (0: none yet).
    pub last_ns: u64,
    /// Which of the four position frames (J1+J2, J3+J4, J5+J6, gripper) have arrived, one
    /// bit each.
    pub seen: u8,
}

impl PiperFeedback {
    /// Whether every joint and the gripper have been reported at least once.
    pub fn complete(&self) -> bool {
        self.seen == 0b1111
    }

    /// Folds one frame received at `now_ns` in; returns whether it was Piper feedback.
    pub fn apply(&mut self, f: &CanFrame, now_ns: u64) -> bool {
        let d = f.data();
        if d.len() < 8 {
            return false;
        }
        let i32_at = |o: usize| i32::from_be_bytes([d[o], d[o + 1], d[o + 2], d[o + 3]]);
        let bit = match f.raw_id() as u16 {
            id::FB_12 => {
                self.joints[..2].copy_from_slice(&[mdeg_to_rad(i32_at(0)), mdeg_to_rad(i32_at(4))]);
                1
            }
            id::FB_34 => {
                self.joints[2..4]
                    .copy_from_slice(&[mdeg_to_rad(i32_at(0)), mdeg_to_rad(i32_at(4))]);
                2
            }
            id::FB_56 => {
                self.joints[4..].copy_from_slice(&[mdeg_to_rad(i32_at(0)), mdeg_to_rad(i32_at(4))]);
                4
            }
            id::FB_GRIPPER => {
                self.gripper_mm = i32_at(0) as f32 / 1000.0;
                8
            }
            id::STATUS => {
                self.arm_status = d[1];
                self.error_code = u16::from_be_bytes([d[6], d[7]]);
                0
            }
            _ => return false,
        };
        self.frames += 1;
        if bit != 0 {
            self.seen |= bit;
            self.last_ns = now_ns;
        }
        true
    }
}

/// One Piper arm on one CAN interface, behind its safety filter.
pub struct PiperArm {
    sock: CanSocket,
    iface: Arc<str>,
    filter: SafetyFilter,
    gripper_max_mm: f32,
    effort_mnm: u16,
    feedback: PiperFeedback,
    feedback_timeout_ns: u64,
    sent: u64,
}

/// Feedback older than this is taken for lost unless [`PiperArm::set_feedback_timeout_ns`]
/// says otherwise, ns (the Piper reports at ~200 Hz).
pub const FEEDBACK_TIMEOUT_NS: u64 = 500_000_000;

impl PiperArm {
    /// Opens the arm on interface `iface` (e.g. `can0`) for a control loop of `period_ns`.
    pub fn open(iface: &str, limits: ArmLimits, period_ns: u64) -> Result<Self, RobotError> {
        let sock = CanSocket::open(iface).map_err(|e| RobotError::Bus {
            iface: iface.into(),
            source: e,
        })?;
        Self::on_socket(sock, iface, limits, period_ns)
    }

    /// Drives the arm through an already open socket (any `CanSocket`, including one made
    /// from a Unix `SOCK_SEQPACKET` socketpair for tests) for a control loop of
    /// `period_ns`; `name` labels errors.
    pub fn on_socket(
        sock: CanSocket,
        name: &str,
        limits: ArmLimits,
        period_ns: u64,
    ) -> Result<Self, RobotError> {
        limits.validate().map_err(RobotError::Config)?;
        sock.set_nonblocking(true).map_err(|e| RobotError::Bus {
            iface: name.into(),
            source: e,
        })?;
        Ok(PiperArm {
            sock,
            iface: name.into(),
            filter: SafetyFilter::new(limits, period_ns),
            gripper_max_mm: 70.0,
            effort_mnm: 1000,
            feedback: PiperFeedback::default(),
            feedback_timeout_ns: FEEDBACK_TIMEOUT_NS,
            sent: 0,
        })
    }

    /// Sets how old feedback may be before the arm is no longer commanded, ns.
    pub fn set_feedback_timeout_ns(&mut self, ns: u64) {
        self.feedback_timeout_ns = ns;
    }

    /// The interface name (or the label given to [`PiperArm::on_socket`]).
    pub fn name(&self) -> &str {
        &self.iface
    }

    fn send(&mut self, f: &CanFrame) -> Result<(), RobotError> {
        self.sock.write_frame(f).map_err(|e| {
            if e.kind() == std::io::ErrorKind::WouldBlock || e.raw_os_error() == Some(libc::ENOBUFS)
            {
                RobotError::TxFull {
                    iface: self.iface.clone(),
                }
            } else {
                RobotError::Bus {
                    iface: self.iface.clone(),
                    source: e,
                }
            }
        })?;
        self.sent += 1;
        Ok(())
    }

    /// Enables all motors and selects CAN command control, joint moves, at `speed_pct`.
    pub fn enable(&mut self, speed_pct: u8) -> Result<(), RobotError> {
        self.send(&frame(id::ENABLE, &[0x07, 0x02, 0, 0, 0, 0, 0, 0]))?;
        self.send(&frame(
            id::MODE,
            &[0x01, 0x01, speed_pct.min(100), 0x00, 0, 0, 0, 0],
        ))
    }

    /// Disables all motors.
    pub fn disable(&mut self) -> Result<(), RobotError> {
        self.send(&frame(id::ENABLE, &[0x07, 0x01, 0, 0, 0, 0, 0, 0]))
    }

    /// Latches the e-stop in the filter and sends the arm's e-stop frame.
    pub fn estop(&mut self) -> Result<(), RobotError> {
        self.filter.estop();
        self.send(&frame(id::ESTOP, &[0x01, 0, 0, 0, 0, 0, 0, 0]))
    }

    /// Clears the e-stop (operator action) and tells the arm to resume.
    pub fn reset_estop(&mut self) -> Result<(), RobotError> {
        self.filter.reset_estop();
        self.send(&frame(id::ESTOP, &[0x02, 0, 0, 0, 0, 0, 0, 0]))
    }

    /// One control tick at `now_ns`: seeds the filter from fresh feedback (or unseeds it
    /// when feedback went silent), passes the target through the filter, and streams the
    /// safe target (four frames) unless it holds. `hold` is the control loop's own reason
    /// to hold (late, stale, stall, no chunk), if any.
    pub fn tick(
        &mut self,
        target: &[f32; ARM_DOF],
        hold: Option<HoldReason>,
        now_ns: u64,
    ) -> Result<TickOutcome, RobotError> {
        if self.feedback_fresh(now_ns) {
            if !self.filter.is_seeded() {
                self.seed_from_feedback(now_ns);
            }
        } else {
            self.filter.unseed();
        }
        let out = self.filter.tick(target, hold, now_ns);
        if let TickOutcome::Stream { target, .. } = out {
            for f in target_frames(&target, self.gripper_max_mm, self.effort_mnm) {
                self.send(&f)?;
            }
        }
        Ok(out)
    }

    /// Whether every position has been reported and the newest report is within the
    /// feedback timeout at `now_ns`.
    pub fn feedback_fresh(&self, now_ns: u64) -> bool {
        self.feedback.complete()
            && now_ns.saturating_sub(self.feedback.last_ns) <= self.feedback_timeout_ns
    }

    /// Reads every feedback frame waiting on the socket (non-blocking), stamping them
    /// `now_ns`; returns how many were Piper feedback.
    pub fn poll_feedback(&mut self, now_ns: u64) -> Result<usize, RobotError> {
        let mut n = 0;
        loop {
            match self.sock.read_frame() {
                Ok(f) => n += self.feedback.apply(&f, now_ns) as usize,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(n),
                Err(e) => {
                    return Err(RobotError::Bus {
                        iface: self.iface.clone(),
                        source: e,
                    });
                }
            }
        }
    }

    /// Seeds the filter from the measured joints at `now_ns`, so the first command's step
    /// is speed-limited from where the arm is; false if feedback is incomplete.
    /// [`PiperArm::tick`] does this by itself when fresh feedback arrives.
    pub fn seed_from_feedback(&mut self, now_ns: u64) -> bool {
        if !self.feedback.complete() {
            return false;
        }
        let f = &self.feedback;
        let mut m = [0.0f32; ARM_DOF];
        m[..6].copy_from_slice(&f.joints);
        m[6] = f.gripper_mm / self.gripper_max_mm;
        // The arm was there when it said so: travel is allowed from that moment.
        self.filter.seed(&m, f.last_ns.min(now_ns))
    }

    /// Whether the filter knows where the arm is (seeded from feedback).
    pub fn is_seeded(&self) -> bool {
        self.filter.is_seeded()
    }

    /// Whether the e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.filter.is_estopped()
    }

    /// The last decoded feedback.
    pub fn feedback(&self) -> &PiperFeedback {
        &self.feedback
    }

    /// Frames sent so far.
    pub fn frames_sent(&self) -> u64 {
        self.sent
    }

    /// Why the filter would hold now with no new target (position unknown, or e-stop).
    pub fn idle_reason(&self) -> Option<HoldReason> {
        if self.filter.is_estopped() {
            Some(HoldReason::EStop)
        } else if !self.filter.is_seeded() {
            Some(HoldReason::NoFeedback)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_conversions_round_trip() {
        for r in [-3.1f32, -1.0, 0.0, 0.0001, 0.5, 2.618] {
            assert!((mdeg_to_rad(rad_to_mdeg(r)) - r).abs() < 1e-5, "{r}");
        }
        assert_eq!(rad_to_mdeg(std::f32::consts::FRAC_PI_2), 90_000);
        assert_eq!(rad_to_mdeg(-std::f32::consts::PI), -180_000);
    }
}
