//! The protocol's codes as enums, beside the messages that carry them: a chunk's error
//! code, the daemon's state, the hold reasons and the faults. Each enum's values are the
//! wire constants of [`crate::msg`] (`error`, `state`, `hold`, `fault`), each has `ALL`
//! (every value, in wire order), a `NAME` for the Python mirror (`m2tok-layout` prints
//! them and `tools/client/test_client.py` checks its mirror against them) and a short
//! operator's text for logs.

use crate::msg::{error, fault, hold, state};

/// Declares a `u32`-valued protocol enum with `ALL`, `value`, `from_value`, `name`, `text`.
macro_rules! protocol_enum {
    ($(#[$doc:meta])* $ty:ident, $what:literal {
        $($(#[$vdoc:meta])* $v:ident = $code:expr, $name:literal, $text:literal;)*
    }) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $ty {
            $($(#[$vdoc])* $v = $code,)*
        }

        impl $ty {
            /// Every value, in wire order.
            pub const ALL: &'static [$ty] = &[$($ty::$v),*];

            #[doc = concat!("The wire value (", $what, ").")]
            pub const fn value(self) -> u32 {
                self as u32
            }

            /// The enum value with this wire value, if any.
            pub fn from_value(v: u32) -> Option<$ty> {
                Self::ALL.iter().copied().find(|x| x.value() == v)
            }

            /// The constant's name in the protocol (`BAD_INPUT`).
            pub const fn name(self) -> &'static str {
                match self {
                    $($ty::$v => $name,)*
                }
            }

            /// A few words for an operator's log.
            pub const fn text(self) -> &'static str {
                match self {
                    $($ty::$v => $text,)*
                }
            }
        }
    };
}

protocol_enum! {
    /// [`crate::ChunkMsg::error`]: 0 is a valid chunk, anything else means its actions are
    /// not to be played.
    ChunkError, "a code" {
        /// The chunk is valid.
        None = error::NONE, "NONE", "none";
        /// The observation's layout or fields were invalid.
        BadMessage = error::BAD_MESSAGE, "BAD_MESSAGE", "bad message";
        /// The policy refused the observation's values.
        BadInput = error::BAD_INPUT, "BAD_INPUT", "bad input";
        /// The instruction could not be tokenized.
        BadText = error::BAD_TEXT, "BAD_TEXT", "bad instruction";
        /// The frame is not the daemon's configured size.
        WrongFrameSize = error::WRONG_FRAME_SIZE, "WRONG_FRAME_SIZE", "wrong frame size";
        /// The model failed on a valid observation.
        ModelFault = error::MODEL_FAULT, "MODEL_FAULT", "model fault";
        /// The e-stop is latched.
        Estopped = error::ESTOPPED, "ESTOPPED", "e-stopped";
    }
}

protocol_enum! {
    /// [`crate::HealthMsg::state`].
    State, "a code" {
        /// Streaming the policy's targets.
        Running = state::RUNNING, "RUNNING", "RUNNING";
        /// Holding the last safe target.
        Holding = state::HOLDING, "HOLDING", "HOLDING";
        /// The e-stop is latched.
        Estopped = state::ESTOPPED, "ESTOPPED", "ESTOPPED";
        /// A fault is active; the arms hold.
        Faulted = state::FAULTED, "FAULTED", "FAULTED";
    }
}

protocol_enum! {
    /// Why a tick streamed nothing new: one bit each in [`crate::HealthMsg::hold_reasons`].
    HoldReason, "a bit" {
        /// No chunk to play: none arrived yet, or the playing one ran out.
        NoChunk = hold::NO_CHUNK, "NO_CHUNK", "no chunk";
        /// A target value was NaN or infinite.
        NonFinite = hold::NON_FINITE, "NON_FINITE", "non-finite target";
        /// The chunk's observation is older than the deadline.
        Late = hold::LATE, "LATE", "late chunk";
        /// The observation behind the newest chunk was already stale when it arrived.
        Stale = hold::STALE, "STALE", "stale chunk";
        /// The arm's measured position is unknown: it is never commanded blind.
        NoFeedback = hold::NO_FEEDBACK, "NO_FEEDBACK", "no feedback";
        /// The control loop stalled past its bound.
        Stall = hold::STALL, "STALL", "stall";
        /// The CAN bus failed.
        Bus = hold::BUS, "BUS", "CAN bus";
        /// The e-stop is latched.
        EStop = hold::ESTOP, "ESTOP", "e-stop";
    }
}

protocol_enum! {
    /// Conditions that put the daemon in [`State::Faulted`]: one bit each in
    /// [`crate::HealthMsg::faults`].
    Fault, "a bit" {
        /// The control loop stalled past `stall_ms`.
        Stall = fault::STALL, "STALL", "stall";
        /// The model failed on a valid observation.
        Model = fault::MODEL, "MODEL", "model";
        /// An arm's CAN bus failed.
        Bus = fault::BUS, "BUS", "CAN bus";
    }
}

impl HoldReason {
    /// This reason's bit in the health message's `hold_reasons`.
    pub const fn bit(self) -> u32 {
        self.value()
    }
}

impl Fault {
    /// This fault's bit in the health message's `faults`.
    pub const fn bit(self) -> u32 {
        self.value()
    }
}

/// A set of one-bit protocol values (hold reasons, faults) shown as their texts joined by
/// ", " (`late chunk, e-stop`), without allocating.
pub struct BitsText<T: 'static>(pub u32, pub &'static [T], pub fn(T) -> (u32, &'static str));

impl<T: Copy> core::fmt::Display for BitsText<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let mut first = true;
        for &x in self.1 {
            let (bit, text) = (self.2)(x);
            if self.0 & bit != 0 {
                f.write_str(if first { "" } else { ", " })?;
                f.write_str(text)?;
                first = false;
            }
        }
        Ok(())
    }
}

/// The hold reasons in `bits`, as words.
pub fn hold_text(bits: u32) -> BitsText<HoldReason> {
    BitsText(bits, HoldReason::ALL, |h| (h.bit(), h.text()))
}

/// The faults in `bits`, as words.
pub fn fault_text(bits: u32) -> BitsText<Fault> {
    BitsText(bits, Fault::ALL, |x| (x.bit(), x.text()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enums_round_trip_their_wire_values() {
        for e in ChunkError::ALL {
            assert_eq!(ChunkError::from_value(e.value()), Some(*e));
        }
        for s in State::ALL {
            assert_eq!(State::from_value(s.value()), Some(*s));
        }
        assert_eq!(ChunkError::from_value(99), None);
        // One bit each, all distinct.
        let bits: u32 = HoldReason::ALL.iter().map(|h| h.bit()).sum();
        assert_eq!(bits.count_ones() as usize, HoldReason::ALL.len());
        assert!(HoldReason::ALL.iter().all(|h| h.bit().is_power_of_two()));
        assert!(Fault::ALL.iter().all(|x| x.bit().is_power_of_two()));
        assert_eq!(
            hold_text(hold::LATE | hold::ESTOP).to_string(),
            "late chunk, e-stop"
        );
        assert_eq!(fault_text(0).to_string(), "");
    }
}
