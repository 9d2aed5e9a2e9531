//! What the operator reads while the daemon serves. The serving loops never log: the
//! control loop stores its state, hold reasons and faults in atomics every tick, and
//! both loops leave a [`Note`] when something fails (the refused observation and why,
//! the model's error, the CAN driver's error), with a `try_lock`, so neither allocates nor
//! waits. The housekeeping thread polls them ([`Watch::poll`], every 20 ms) and logs what
//! changed: state changes (running, holding and why, faulted and why, e-stopped and
//! released), refused observations with the reason, model faults with the error, deadline
//! misses, observations superseded before they were served, CAN errors and the bus's
//! recovery. Repeats are rate-limited per kind: at most one line a second, and the count
//! of the ones folded in follows in the next line.

use super::Shared;
use crate::logging::Note;
use log::Level;
use m2tok_client::codes::{ChunkError, State, fault_text, hold_text};
use m2tok_client::msg::{fault, hold, state};
use std::fmt;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// The control loop's view of the robot, written every tick.
pub struct Status {
    /// A [`state`] code.
    pub state: AtomicU32,
    /// [`hold`] bits.
    pub holds: AtomicU32,
    /// [`fault`] bits.
    pub faults: AtomicU32,
}

impl Default for Status {
    /// What health says before the first tick: holding, no chunk yet.
    fn default() -> Self {
        Status {
            state: AtomicU32::new(state::HOLDING),
            holds: AtomicU32::new(hold::NO_CHUNK),
            faults: AtomicU32::new(0),
        }
    }
}

impl Status {
    /// Stores one tick's state.
    pub fn store(&self, st: u32, holds: u32, faults: u32) {
        self.state.store(st, Ordering::Relaxed);
        self.holds.store(holds, Ordering::Relaxed);
        self.faults.store(faults, Ordering::Relaxed);
    }
}

/// The newest failure of one kind: a sequence number it belongs to, a code and the text.
#[derive(Clone, Copy, Debug, Default)]
pub struct Failure {
    /// Observation sequence number, or arm index for a bus error.
    pub id: u64,
    /// An [`error`] code (refusals) or 0.
    pub code: u32,
    /// What went wrong.
    pub note: Note,
}

/// Where the loops leave their newest failures.
#[derive(Default)]
pub struct Notes {
    /// The newest refused observation.
    pub refusal: Mutex<Failure>,
    /// The newest model failure on a valid observation.
    pub model: Mutex<Failure>,
    /// The newest CAN error (`id`: the arm).
    pub bus: Mutex<Failure>,
}

impl Notes {
    /// Records a failure in `slot` unless the housekeeping thread holds it this instant
    /// (then this one is lost; the counters still count it). Formats in place.
    pub fn record(slot: &Mutex<Failure>, id: u64, code: u32, args: fmt::Arguments<'_>) {
        if let Ok(mut f) = slot.try_lock() {
            f.id = id;
            f.code = code;
            f.note.set(args);
        }
    }
}

/// The protocol name of a chunk error code.
pub fn error_name(code: u32) -> &'static str {
    ChunkError::from_value(code).map_or("unknown", ChunkError::name)
}

/// The state with its reasons: `HOLDING (late chunk)`, `FAULTED (stall; holding: stall)`.
struct StateText {
    state: u32,
    holds: u32,
    faults: u32,
}

impl fmt::Display for StateText {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(State::from_value(self.state).map_or("?", State::text))?;
        match (self.faults, self.holds) {
            (0, 0) => Ok(()),
            (0, h) => write!(f, " ({})", hold_text(h)),
            (x, 0) => write!(f, " ({})", fault_text(x)),
            (x, h) => write!(f, " ({}; holding: {})", fault_text(x), hold_text(h)),
        }
    }
}

/// At most one line a second per kind; what it holds back is counted.
#[derive(Clone, Copy, Default)]
struct Limit {
    last: Option<Instant>,
    held_back: u64,
}

impl Limit {
    const EVERY: Duration = Duration::from_secs(1);

    /// Whether a line may go out now; if not, it is counted as held back.
    fn allow(&mut self, now: Instant) -> bool {
        if self
            .last
            .is_none_or(|t| now.duration_since(t) >= Self::EVERY)
        {
            self.last = Some(now);
            true
        } else {
            self.held_back += 1;
            false
        }
    }

    /// The count held back since the last line, reset.
    fn take_held_back(&mut self) -> u64 {
        std::mem::take(&mut self.held_back)
    }
}

/// A suffix naming the lines folded into this one.
struct HeldBack(u64);

impl fmt::Display for HeldBack {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0 > 0 {
            write!(f, " (+{} more in the last second)", self.0)?;
        }
        Ok(())
    }
}

/// Kinds of line, each with its own [`Limit`].
#[derive(Clone, Copy)]
enum Kind {
    State,
    Refused,
    Model,
    Misses,
    Superseded,
    Bus,
}

const KINDS: usize = 6;

/// The housekeeping thread's memory of what it has logged.
pub struct Watch {
    state: u32,
    holds: u32,
    faults: u32,
    bad_inputs: u64,
    misses: u64,
    superseded: u64,
    limits: [Limit; KINDS],
}

impl Default for Watch {
    fn default() -> Self {
        Watch::new()
    }
}

impl Watch {
    /// What the daemon starts with: holding for a first chunk, every counter at zero.
    pub fn new() -> Watch {
        Watch {
            state: state::HOLDING,
            holds: hold::NO_CHUNK,
            faults: 0,
            bad_inputs: 0,
            misses: 0,
            superseded: 0,
            limits: [Limit::default(); KINDS],
        }
    }

    /// Logs what changed in `shared` since the last poll, through `out(level, line)`
    /// (the daemon passes the `log` facade; tests collect the lines).
    pub fn poll(
        &mut self,
        shared: &Shared,
        now: Instant,
        out: &mut dyn FnMut(Level, fmt::Arguments<'_>),
    ) {
        let s = &shared.status;
        let (st, holds, faults) = (
            s.state.load(Ordering::Relaxed),
            s.holds.load(Ordering::Relaxed),
            s.faults.load(Ordering::Relaxed),
        );
        if (st, holds, faults) != (self.state, self.holds, self.faults) {
            let was = StateText {
                state: self.state,
                holds: self.holds,
                faults: self.faults,
            };
            let is = StateText {
                state: st,
                holds,
                faults,
            };
            // E-stop changes and new faults always go out; hold reasons flapping with the
            // chunks' timing are rate-limited.
            let always = (st == state::ESTOPPED) != (self.state == state::ESTOPPED)
                || faults & !self.faults != 0
                || (self.faults & fault::BUS != 0 && faults & fault::BUS == 0);
            let lim = &mut self.limits[Kind::State as usize];
            if always || lim.allow(now) {
                let n = lim.take_held_back();
                let level = match st {
                    state::RUNNING => Level::Info,
                    _ => Level::Warn,
                };
                out(level, format_args!("state {was} → {is}{}", HeldBack(n)));
                if self.faults & fault::BUS != 0 && faults & fault::BUS == 0 {
                    out(Level::Info, format_args!("CAN bus recovered"));
                }
            }
            (self.state, self.holds, self.faults) = (st, holds, faults);
        }
        let stats = &shared.stats;
        let bad = stats.bad_inputs.load(Ordering::Relaxed);
        if bad > self.bad_inputs {
            let new = bad - self.bad_inputs;
            self.bad_inputs = bad;
            let lim = &mut self.limits[Kind::Refused as usize];
            lim.held_back += new - 1;
            if lim.allow(now) {
                let n = lim.take_held_back();
                if let Ok(f) = shared.notes.refusal.lock() {
                    out(
                        Level::Warn,
                        format_args!(
                            "observation {} refused ({}): {}{}",
                            f.id,
                            error_name(f.code),
                            f.note.as_str(),
                            HeldBack(n)
                        ),
                    );
                }
            }
        }
        if faults & fault::MODEL != 0 && self.limits[Kind::Model as usize].allow(now) {
            let n = self.limits[Kind::Model as usize].take_held_back();
            if let Ok(f) = shared.notes.model.lock() {
                out(
                    Level::Error,
                    format_args!(
                        "model failed on observation {}: {}{}",
                        f.id,
                        f.note.as_str(),
                        HeldBack(n)
                    ),
                );
            }
        }
        let misses = stats.deadline_misses.load(Ordering::Relaxed);
        if misses > self.misses {
            let new = misses - self.misses;
            self.misses = misses;
            let lim = &mut self.limits[Kind::Misses as usize];
            lim.held_back += new - 1;
            if lim.allow(now) {
                let n = lim.take_held_back() + 1;
                out(
                    Level::Warn,
                    format_args!(
                        "{n} chunk(s) arrived after their last step (deadline miss; {misses} in all)"
                    ),
                );
            }
        }
        let superseded = stats.dropped_observations.load(Ordering::Relaxed);
        if superseded > self.superseded {
            let new = superseded - self.superseded;
            self.superseded = superseded;
            let lim = &mut self.limits[Kind::Superseded as usize];
            lim.held_back += new - 1;
            if lim.allow(now) {
                let n = lim.take_held_back() + 1;
                out(
                    Level::Debug,
                    format_args!(
                        "{n} observation(s) superseded before they were served ({superseded} in all)"
                    ),
                );
            }
        }
        if faults & fault::BUS != 0 && self.limits[Kind::Bus as usize].allow(now) {
            let n = self.limits[Kind::Bus as usize].take_held_back();
            if let Ok(f) = shared.notes.bus.lock() {
                out(
                    Level::Error,
                    format_args!("arm {}: {}{}", f.id, f.note.as_str(), HeldBack(n)),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use m2tok_client::msg::error;

    fn lines(w: &mut Watch, shared: &Shared, at: Instant) -> Vec<String> {
        let mut v = Vec::new();
        w.poll(shared, at, &mut |l, a| v.push(format!("{l} {a}")));
        v
    }

    #[test]
    fn state_changes_and_refusals_are_logged_with_their_reasons() {
        let shared = Shared::new();
        let mut w = Watch::new();
        let t0 = Instant::now();
        assert!(lines(&mut w, &shared, t0).is_empty(), "nothing changed yet");
        shared.status.store(state::HOLDING, hold::LATE, 0);
        assert_eq!(
            lines(&mut w, &shared, t0),
            ["WARN state HOLDING (no chunk) → HOLDING (late chunk)"]
        );
        shared.stats.bad_inputs.fetch_add(3, Ordering::Relaxed);
        Notes::record(
            &shared.notes.refusal,
            41,
            error::BAD_INPUT,
            format_args!("qpos: value {} is not finite", 3),
        );
        assert_eq!(
            lines(&mut w, &shared, t0),
            [
                "WARN observation 41 refused (BAD_INPUT): qpos: value 3 is not finite (+2 more in the last second)"
            ]
        );
        // Within the second: held back, then folded into the next line.
        shared.stats.bad_inputs.fetch_add(1, Ordering::Relaxed);
        assert!(lines(&mut w, &shared, t0 + Duration::from_millis(500)).is_empty());
        shared.stats.bad_inputs.fetch_add(1, Ordering::Relaxed);
        let l = lines(&mut w, &shared, t0 + Duration::from_millis(1100));
        assert!(l[0].ends_with("(+1 more in the last second)"), "{l:?}");
        // E-stop goes out at once, even inside the state line's second.
        shared.status.store(state::ESTOPPED, hold::ESTOP, 0);
        assert_eq!(
            lines(&mut w, &shared, t0 + Duration::from_millis(1200)),
            ["WARN state HOLDING (late chunk) → ESTOPPED (e-stop)"]
        );
    }

    #[test]
    fn a_bus_fault_logs_the_driver_error_and_its_recovery() {
        let shared = Shared::new();
        let mut w = Watch::new();
        let t0 = Instant::now();
        Notes::record(
            &shared.notes.bus,
            1,
            0,
            format_args!("CAN can1: {}", "network is down"),
        );
        shared.status.store(state::FAULTED, hold::BUS, fault::BUS);
        assert_eq!(
            lines(&mut w, &shared, t0),
            [
                "WARN state HOLDING (no chunk) → FAULTED (CAN bus; holding: CAN bus)",
                "ERROR arm 1: CAN can1: network is down"
            ]
        );
        shared.status.store(state::RUNNING, 0, 0);
        assert_eq!(
            lines(&mut w, &shared, t0 + Duration::from_millis(100)),
            [
                "INFO state FAULTED (CAN bus; holding: CAN bus) → RUNNING",
                "INFO CAN bus recovered"
            ]
        );
    }
}
