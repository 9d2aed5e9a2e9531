//! `m2tok-layout`: prints every message field's offset and size, and every protocol
//! constant (error codes, states, hold and fault bits, command ids), as JSON lines, for the
//! test that the Python client's mirror matches the Rust side exactly.

use m2tok_client::codes::{ChunkError, Fault, HoldReason, State};
use m2tok_client::msg::command;
use std::process::ExitCode;

const USAGE: &str = "usage: m2tok-layout
  prints every message field (offset, size) and protocol constant as JSON lines
  m2tok-layout --help";

/// `Some(code)` when the program must stop with that exit code instead of printing the table.
fn parse_args() -> Option<ExitCode> {
    let mut p = lexopt::Parser::from_env();
    match p.next() {
        Ok(None) => None,
        Ok(Some(lexopt::Arg::Long("help") | lexopt::Arg::Short('h'))) => {
            Some(print_lines(&[USAGE.to_owned()]))
        }
        Ok(Some(arg)) => {
            eprintln!("m2tok-layout: {}\n{USAGE}", arg.unexpected());
            Some(ExitCode::from(2))
        }
        Err(e) => {
            eprintln!("m2tok-layout: {e}\n{USAGE}");
            Some(ExitCode::from(2))
        }
    }
}

/// Writes `lines` to stdout; a reader that left early (`| head -1`) is not a failure (this
/// crate keeps to the project's CLI conventions without linking `m2tok_weights::cli`).
fn print_lines(lines: &[String]) -> ExitCode {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match lines.iter().try_for_each(|l| writeln!(out, "{l}")) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            eprintln!("m2tok-layout: <stdout>: {e}");
            ExitCode::FAILURE
        }
        _ => ExitCode::SUCCESS,
    }
}

fn main() -> ExitCode {
    if let Some(code) = parse_args() {
        return code;
    }
    let mut lines: Vec<String> = m2tok_client::msg::layout_table()
        .into_iter()
        .map(|(name, offset, size)| {
            format!("{{\"field\": \"{name}\", \"offset\": {offset}, \"size\": {size}}}")
        })
        .collect();
    lines.push(format!(
        "{{\"field\": \"version\", \"offset\": {}, \"size\": 0}}",
        m2tok_client::msg::LAYOUT_VERSION
    ));
    // The codes come from their enums (`m2tok_client::codes`), so the Python mirror is
    // checked against the enums themselves.
    let mut consts: Vec<(String, u64)> = Vec::new();
    let mut add =
        |group: &str, name: &str, value: u64| consts.push((format!("{group}.{name}"), value));
    for e in ChunkError::ALL {
        add("ERROR", e.name(), e.value() as u64);
    }
    for s in State::ALL {
        add("STATE", s.name(), s.value() as u64);
    }
    for h in HoldReason::ALL {
        add("HOLD", h.name(), h.bit() as u64);
    }
    for f in Fault::ALL {
        add("FAULT", f.name(), f.bit() as u64);
    }
    add("COMMAND", "ESTOP", command::ESTOP as u64);
    add("COMMAND", "RESET_ESTOP", command::RESET_ESTOP as u64);
    for period in [20_000_000, 100_000_000] {
        add(
            "DAEMON_TIMEOUT_NS",
            &period.to_string(),
            m2tok_client::msg::daemon_timeout_ns(period),
        );
    }
    lines.extend(
        consts
            .into_iter()
            .map(|(name, value)| format!("{{\"const\": \"{name}\", \"value\": {value}}}")),
    );
    print_lines(&lines)
}
