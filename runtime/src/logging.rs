//! Levelled logging for the programs: the `log` facade, one line per record on stderr
//!
//! `2026-12-16T21:50:01.123Z WARN  m2tokd: observation 41 refused: ...`
//!
//! (UTC timestamp to the millisecond, level, target, message). The level comes from
//! `RUST_LOG` as the `env_logger` convention writes it: a default level and
//! `target=level` overrides separated by commas (`info`, `warn,m2tokd=debug`,
//! `iceoryx2=error`); unset, `info`. iceoryx2's own records go through the same logger
//! under the target `iceoryx2`, at its level here (`IOX2_LOG_LEVEL`, iceoryx2's variable,
//! still overrides it).
//!
//! Writing a record allocates nothing (the timestamp and the message are formatted
//! straight into the locked stderr), but it is a blocking write: the serving loops do
//! not log themselves; they leave notes that the daemon's housekeeping thread turns into
//! records (`daemon::watch`).

use log::{Level, LevelFilter, Log, Metadata, Record};
use std::fmt::{self, Write as _};
use std::io::Write as _;
use std::sync::OnceLock;
use std::time::{SystemTime, UNIX_EPOCH};

/// The most specific-first filter parsed from `RUST_LOG`.
struct Filter {
    default: LevelFilter,
    /// (target prefix, level), longest prefix first.
    targets: Vec<(String, LevelFilter)>,
}

impl Filter {
    fn parse(spec: &str) -> Filter {
        let mut f = Filter {
            default: LevelFilter::Info,
            targets: Vec::new(),
        };
        for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part.split_once('=') {
                Some((target, level)) => {
                    if let Ok(l) = level.trim().parse() {
                        f.targets.push((target.trim().to_string(), l));
                    }
                }
                None => {
                    if let Ok(l) = part.parse() {
                        f.default = l;
                    }
                }
            }
        }
        f.targets.sort_by_key(|(t, _)| std::cmp::Reverse(t.len()));
        f
    }

    fn level_for(&self, target: &str) -> LevelFilter {
        self.targets
            .iter()
            .find(|(t, _)| target.starts_with(t.as_str()))
            .map_or(self.default, |&(_, l)| l)
    }

    fn max(&self) -> LevelFilter {
        self.targets
            .iter()
            .map(|&(_, l)| l)
            .fold(self.default, std::cmp::max)
    }
}

struct StderrLogger {
    filter: Filter,
}

impl Log for StderrLogger {
    fn enabled(&self, m: &Metadata<'_>) -> bool {
        m.level() <= self.filter.level_for(m.target())
    }

    fn log(&self, r: &Record<'_>) {
        if !self.enabled(r.metadata()) {
            return;
        }
        let mut err = std::io::stderr().lock();
        let _ = writeln!(
            err,
            "{} {:<5} {}: {}",
            Utc(SystemTime::now()),
            r.level(),
            r.target(),
            r.args()
        );
    }

    fn flush(&self) {
        let _ = std::io::stderr().flush();
    }
}

/// iceoryx2's records, forwarded to the `log` facade under the target `iceoryx2`.
struct Iceoryx2Forward;

impl iceoryx2_log::Log for Iceoryx2Forward {
    fn log(
        &self,
        level: iceoryx2_log::LogLevel,
        origin: fmt::Arguments<'_>,
        message: fmt::Arguments<'_>,
    ) {
        use iceoryx2_log::LogLevel as L;
        let level = match level {
            L::Trace => Level::Trace,
            L::Debug => Level::Debug,
            L::Info => Level::Info,
            L::Warn => Level::Warn,
            L::Error | L::Fatal => Level::Error,
        };
        log::log!(target: "iceoryx2", level, "{origin}: {message}");
    }
}

static LOGGER: OnceLock<StderrLogger> = OnceLock::new();
static ICEORYX2: Iceoryx2Forward = Iceoryx2Forward;

/// Installs the logger (see the module doc) from `RUST_LOG`, and routes iceoryx2's
/// records through it. Call once at the start of `main`, before any iceoryx2 call;
/// later calls do nothing.
pub fn init() {
    init_with(&std::env::var("RUST_LOG").unwrap_or_default());
}

/// [`init`] with an explicit filter spec instead of `RUST_LOG`.
pub fn init_with(spec: &str) {
    let mut first = false;
    let logger = LOGGER.get_or_init(|| {
        first = true;
        StderrLogger {
            filter: Filter::parse(spec),
        }
    });
    if !first {
        return;
    }
    if log::set_logger(logger).is_ok() {
        log::set_max_level(logger.filter.max());
    }
    let iox = match logger.filter.level_for("iceoryx2") {
        LevelFilter::Off | LevelFilter::Error => iceoryx2_log::LogLevel::Error,
        LevelFilter::Warn => iceoryx2_log::LogLevel::Warn,
        LevelFilter::Info => iceoryx2_log::LogLevel::Info,
        LevelFilter::Debug => iceoryx2_log::LogLevel::Debug,
        LevelFilter::Trace => iceoryx2_log::LogLevel::Trace,
    };
    iceoryx2_log::set_logger(&ICEORYX2);
    iceoryx2_log::set_log_level_from_env_or(iox);
}

/// A UTC time shown as `YYYY-MM-DDTHH:MM:SS.mmmZ`, formatted without allocating.
pub struct Utc(pub SystemTime);

impl fmt::Display for Utc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.0.duration_since(UNIX_EPOCH).unwrap_or_default();
        let secs = d.as_secs();
        let (days, rem) = (secs / 86_400, secs % 86_400);
        let (y, m, day) = civil_from_days(days as i64);
        write!(
            f,
            "{y:04}-{m:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
            rem / 3600,
            rem / 60 % 60,
            rem % 60,
            d.subsec_millis()
        )
    }
}

/// Days since 1970-01-01 → (year, month, day) in the proleptic Gregorian calendar
/// (Howard Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// A short text of bounded size kept inline (no heap): what a serving loop writes about
/// an error for the housekeeping thread to log. Longer text is cut at a character
/// boundary.
#[derive(Clone, Copy)]
pub struct Note {
    buf: [u8; Note::CAPACITY],
    len: usize,
}

impl Note {
    /// Bytes a note holds.
    pub const CAPACITY: usize = 160;

    /// An empty note.
    pub const fn new() -> Note {
        Note {
            buf: [0; Note::CAPACITY],
            len: 0,
        }
    }

    /// Replaces the text with `args`, formatted in place.
    pub fn set(&mut self, args: fmt::Arguments<'_>) {
        self.len = 0;
        let _ = self.write_fmt(args);
    }

    /// The text.
    pub fn as_str(&self) -> &str {
        // Only whole characters are ever copied in.
        std::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }
}

impl Default for Note {
    fn default() -> Self {
        Note::new()
    }
}

impl fmt::Write for Note {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let room = Note::CAPACITY - self.len;
        let mut take = s.len().min(room);
        while !s.is_char_boundary(take) {
            take -= 1;
        }
        self.buf[self.len..self.len + take].copy_from_slice(&s.as_bytes()[..take]);
        self.len += take;
        Ok(())
    }
}

impl fmt::Debug for Note {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn timestamps_are_utc_calendar_dates() {
        let t = |s: u64, ms: u64| {
            Utc(UNIX_EPOCH + Duration::from_secs(s) + Duration::from_millis(ms)).to_string()
        };
        assert_eq!(t(0, 0), "1970-01-01T00:00:00.000Z");
        assert_eq!(t(951_782_400, 5), "2000-02-29T00:00:00.005Z");
        assert_eq!(t(1_797_456_601, 123), "2026-12-16T21:30:01.123Z");
        assert_eq!(t(4_107_542_399, 999), "2100-02-28T23:59:59.999Z");
    }

    #[test]
    fn filter_takes_a_default_and_per_target_levels() {
        let f = Filter::parse("warn, m2tokd=debug ,iceoryx2=error,bogus=nope");
        assert_eq!(f.level_for("m2tokd"), LevelFilter::Debug);
        assert_eq!(f.level_for("iceoryx2"), LevelFilter::Error);
        assert_eq!(f.level_for("other"), LevelFilter::Warn);
        assert_eq!(f.max(), LevelFilter::Debug);
        assert_eq!(Filter::parse("").level_for("x"), LevelFilter::Info);
        assert_eq!(Filter::parse("off").level_for("x"), LevelFilter::Off);
    }

    #[test]
    fn notes_cut_long_text_at_a_character_boundary() {
        let mut n = Note::new();
        n.set(format_args!("qpos: value {} is not finite", 3));
        assert_eq!(n.as_str(), "qpos: value 3 is not finite");
        let long = "é".repeat(Note::CAPACITY);
        n.set(format_args!("{long}"));
        assert_eq!(n.as_str().len(), Note::CAPACITY);
        n.set(format_args!("x{long}"));
        assert!(n.as_str().len() == Note::CAPACITY - 1 && n.as_str().starts_with('x'));
    }
}
