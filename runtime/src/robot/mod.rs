//! Robot output: joint limits and the per-tick safety filter every command passes, and
//! the AgileX Piper CAN driver.

pub mod piper;
pub mod safety;

pub use piper::{PiperArm, PiperFeedback, RobotError};
pub use safety::{ArmLimits, HoldReason, SafetyFilter, TickOutcome};

/// Joint values per arm: 6 joints (rad) and the gripper (normalised opening 0..1).
pub const ARM_DOF: usize = 7;
