//! The command-line conventions every program of the project follows, on top of `lexopt`
//! (this crate is the lowest one every program links, so the rules live here once):
//!
//! - `--help` or `-h` anywhere prints the usage on stdout and exits 0;
//! - an unknown flag, a flag without its value, a malformed value, or a wrong number of
//!   positional arguments is a **usage error**: `PROGRAM: message` and the usage on
//!   stderr, exit code 2 (what the shell's builtins and GNU tools use);
//! - anything starting with `-` is a flag, never a positional argument (`--` ends the
//!   flags, for a file whose name starts with `-`);
//! - a failure while running prints `PROGRAM: error` on stderr and exits 1, or the code the
//!   program's error names (see [`ExitStatus`]);
//! - a reader of stdout that goes away early (`| head -1`) is not a failure: the output
//!   ends there and the program finishes its work and exits 0 ([`print_line`]), where
//!   `println!` would panic (Rust ignores SIGPIPE, so the write fails instead).
//!
//! [`check_conventions`] is the conformance test each program's crate runs on its binaries.

use std::ffi::OsString;
use std::fmt::Display;
use std::path::Path;
use std::process::ExitCode;
use std::str::FromStr;

pub use lexopt::{Arg, Parser, ValueExt};

/// Exit code of a usage error.
pub const USAGE_EXIT: u8 = 2;

/// What was wrong with the command line (exit code [`USAGE_EXIT`]).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

impl From<lexopt::Error> for UsageError {
    fn from(e: lexopt::Error) -> Self {
        UsageError(e.to_string())
    }
}

/// What parsing a command line gives: the program's arguments, or a request for the usage.
pub enum Command<T> {
    /// Run with these arguments.
    Run(T),
    /// `--help` / `-h` was given.
    Help,
}

/// The exit code a program's run error maps to (1 unless the error says otherwise).
pub trait ExitStatus {
    /// The process exit code for this error, 1..=255.
    fn exit_code(&self) -> u8 {
        1
    }
}

impl ExitStatus for String {}
/// A converter option the library refuses (`--type x=y`, a VLA without all its parts) is
/// a usage error like the command line's own.
impl ExitStatus for crate::WeightsError {
    fn exit_code(&self) -> u8 {
        match self {
            crate::WeightsError::Usage(_) => USAGE_EXIT,
            _ => 1,
        }
    }
}

/// Parses the process's arguments with `parse`, runs `run` on them, and turns the outcome
/// into an exit code as the module doc says; `name` prefixes every message.
pub fn main<T, E: Display + ExitStatus>(
    name: &str,
    usage: &str,
    parse: impl FnOnce(&mut Parser) -> Result<Command<T>, UsageError>,
    run: impl FnOnce(T) -> Result<(), E>,
) -> ExitCode {
    main_with(Parser::from_env(), name, usage, parse, run)
}

/// [`main`] on the given arguments (without the program name) instead of the process's.
pub fn main_with_args<T, E: Display + ExitStatus>(
    args: impl IntoIterator<Item = impl Into<OsString>>,
    name: &str,
    usage: &str,
    parse: impl FnOnce(&mut Parser) -> Result<Command<T>, UsageError>,
    run: impl FnOnce(T) -> Result<(), E>,
) -> ExitCode {
    main_with(Parser::from_args(args), name, usage, parse, run)
}

fn main_with<T, E: Display + ExitStatus>(
    mut parser: Parser,
    name: &str,
    usage: &str,
    parse: impl FnOnce(&mut Parser) -> Result<Command<T>, UsageError>,
    run: impl FnOnce(T) -> Result<(), E>,
) -> ExitCode {
    match parse(&mut parser) {
        Ok(Command::Help) => match print_line(usage.trim_end()) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{name}: <stdout>: {e}");
                ExitCode::FAILURE
            }
        },
        Err(e) => {
            eprintln!("{name}: {e}\n{}", usage.trim_end());
            ExitCode::from(USAGE_EXIT)
        }
        Ok(Command::Run(args)) => match run(args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{name}: {e}");
                ExitCode::from(e.exit_code().max(1))
            }
        },
    }
}

/// Writes `text` and a newline to stdout. A reader that has gone (a closed pipe) ends the
/// output quietly and the call succeeds; any other write error is returned.
pub fn print_line(text: &str) -> std::io::Result<()> {
    use std::io::Write;
    match writeln!(std::io::stdout().lock(), "{text}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}

/// The value of the flag just read, parsed as `T`: "--threads: "x" is not a valid value".
pub fn value<T: FromStr>(p: &mut Parser, flag: &str) -> Result<T, UsageError>
where
    T::Err: Display,
{
    let raw = p.value()?;
    let text = raw
        .to_str()
        .ok_or_else(|| UsageError(format!("{flag}: the value is not valid UTF-8")))?;
    text.parse()
        .map_err(|e| UsageError(format!("{flag}: {text:?} is not a valid value ({e})")))
}

/// The value of the flag just read, as a string.
pub fn string(p: &mut Parser, flag: &str) -> Result<String, UsageError> {
    value(p, flag)
}

/// A positive count (threads, steps): 0 is a usage error rather than silently 1.
pub fn positive(p: &mut Parser, flag: &str) -> Result<usize, UsageError> {
    match value::<usize>(p, flag)? {
        0 => Err(UsageError(format!("{flag} must be at least 1"))),
        n => Ok(n),
    }
}

/// A positional argument as a string (file names are UTF-8 in this project's programs).
pub fn positional(v: OsString) -> Result<String, UsageError> {
    v.into_string()
        .map_err(|v| UsageError(format!("argument {v:?} is not valid UTF-8")))
}

/// Exactly `N` positional arguments, or a usage error naming what they are.
pub fn exactly<const N: usize>(pos: Vec<String>, what: &str) -> Result<[String; N], UsageError> {
    let got = pos.len();
    pos.try_into()
        .map_err(|_| UsageError(format!("expected {N} arguments ({what}), got {got}")))
}

/// A program that takes only `--help` and one positional argument (`what` names it).
pub fn one_positional(p: &mut Parser, what: &str) -> Result<Command<String>, UsageError> {
    let mut pos = Vec::new();
    while let Some(arg) = p.next()? {
        match arg {
            Arg::Value(v) => pos.push(positional(v)?),
            Arg::Short('h') | Arg::Long("help") => return Ok(Command::Help),
            other => return Err(other.unexpected().into()),
        }
    }
    let [x] = exactly::<1>(pos, what)?;
    Ok(Command::Run(x))
}

/// `exe` with `args` and no stdin, as the conformance checks run it.
fn exe_command(exe: &Path, args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(exe);
    c.args(args).stdin(std::process::Stdio::null());
    c
}

/// Runs `exe` with `args` and returns (exit code, stdout, stderr); `None` for the code if a
/// signal ended it.
fn run_exe(exe: &Path, args: &[&str]) -> std::io::Result<(Option<i32>, String, String)> {
    let out = exe_command(exe, args).output()?;
    Ok((
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

/// Runs `exe` with `args`, its stdout a pipe whose reading end is already closed (a reader
/// that left at once), and returns (exit code, stderr).
pub fn run_exe_reader_gone(exe: &Path, args: &[&str]) -> std::io::Result<(Option<i32>, String)> {
    let (reader, writer) = std::io::pipe()?;
    drop(reader);
    let out = exe_command(exe, args)
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()?;
    Ok((
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    ))
}

/// The conformance test of the conventions above for one program: `--help` and `-h` exit 0
/// with the usage on stdout, and exit 0 without a panic when stdout's reader is gone;
/// an unknown flag (alone, and after a subcommand in
/// `prefix`) exits 2 naming the flag with the usage on stderr; each flag of
/// `flags_with_values` given without its value exits 2. Returns what failed, if anything.
pub fn check_conventions(
    exe: &Path,
    prefix: &[&str],
    flags_with_values: &[&str],
) -> Result<(), String> {
    let name = exe.file_name().map_or_else(
        || exe.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let run = |args: &[&str]| run_exe(exe, args).map_err(|e| format!("{name}: cannot run: {e}"));
    for help in ["--help", "-h"] {
        let (code, out, _) = run(&[help])?;
        if code != Some(0) || !out.to_lowercase().contains("usage") {
            return Err(format!(
                "{name} {help}: exit {code:?}, stdout {out:?} (want 0 and the usage)"
            ));
        }
    }
    let (code, err) =
        run_exe_reader_gone(exe, &["--help"]).map_err(|e| format!("{name}: cannot run: {e}"))?;
    if code != Some(0) || err.contains("panicked") {
        return Err(format!(
            "{name} --help into a closed pipe: exit {code:?}, stderr {err:?} (want 0, no panic)"
        ));
    }
    let bogus = "--no-such-flag";
    let mut cases: Vec<Vec<&str>> = vec![vec![bogus]];
    if !prefix.is_empty() {
        cases.push(prefix.iter().copied().chain([bogus]).collect());
    }
    for args in &cases {
        let (code, _, err) = run(args)?;
        if code != Some(USAGE_EXIT as i32) || !err.contains(bogus) || !err.contains("usage") {
            return Err(format!(
                "{name} {args:?}: exit {code:?}, stderr {err:?} (want 2, the flag named and the usage)"
            ));
        }
    }
    for flag in flags_with_values {
        let args: Vec<&str> = prefix.iter().copied().chain([*flag]).collect();
        let (code, _, err) = run(&args)?;
        if code != Some(USAGE_EXIT as i32) || !err.contains(flag) {
            return Err(format!(
                "{name} {args:?}: exit {code:?}, stderr {err:?} (want 2 for a flag without its value)"
            ));
        }
    }
    Ok(())
}
