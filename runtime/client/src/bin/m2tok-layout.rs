//! `m2tok-layout`: prints every message field's offset and size, and every protocol
//! constant (error codes, states, hold and fault bits, command ids), as JSON lines, for the
//! test that the Python client's mirror matches the Rust side exactly.

use m2tok_client::msg::{command, error, fault, hold, state};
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
            println!("{USAGE}");
            Some(ExitCode::SUCCESS)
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

fn main() -> ExitCode {
    if let Some(code) = parse_args() {
        return code;
    }
    for (name, offset, size) in m2tok_client::msg::layout_table() {
        println!("{{\"field\": \"{name}\", \"offset\": {offset}, \"size\": {size}}}");
    }
    println!(
        "{{\"field\": \"version\", \"offset\": {}, \"size\": 0}}",
        m2tok_client::msg::LAYOUT_VERSION
    );
    let consts: &[(&str, u64)] = &[
        ("ERROR.NONE", error::NONE as u64),
        ("ERROR.BAD_MESSAGE", error::BAD_MESSAGE as u64),
        ("ERROR.BAD_INPUT", error::BAD_INPUT as u64),
        ("ERROR.BAD_TEXT", error::BAD_TEXT as u64),
        ("ERROR.WRONG_FRAME_SIZE", error::WRONG_FRAME_SIZE as u64),
        ("ERROR.MODEL_FAULT", error::MODEL_FAULT as u64),
        ("ERROR.ESTOPPED", error::ESTOPPED as u64),
        ("STATE.RUNNING", state::RUNNING as u64),
        ("STATE.HOLDING", state::HOLDING as u64),
        ("STATE.ESTOPPED", state::ESTOPPED as u64),
        ("STATE.FAULTED", state::FAULTED as u64),
        ("HOLD.NO_CHUNK", hold::NO_CHUNK as u64),
        ("HOLD.NON_FINITE", hold::NON_FINITE as u64),
        ("HOLD.LATE", hold::LATE as u64),
        ("HOLD.STALE", hold::STALE as u64),
        ("HOLD.NO_FEEDBACK", hold::NO_FEEDBACK as u64),
        ("HOLD.STALL", hold::STALL as u64),
        ("HOLD.BUS", hold::BUS as u64),
        ("HOLD.ESTOP", hold::ESTOP as u64),
        ("FAULT.STALL", fault::STALL as u64),
        ("FAULT.MODEL", fault::MODEL as u64),
        ("FAULT.BUS", fault::BUS as u64),
        ("COMMAND.ESTOP", command::ESTOP as u64),
        ("COMMAND.RESET_ESTOP", command::RESET_ESTOP as u64),
        (
            "DAEMON_TIMEOUT_NS.20000000",
            m2tok_client::msg::daemon_timeout_ns(20_000_000),
        ),
        (
            "DAEMON_TIMEOUT_NS.100000000",
            m2tok_client::msg::daemon_timeout_ns(100_000_000),
        ),
    ];
    for (name, value) in consts {
        println!("{{\"const\": \"{name}\", \"value\": {value}}}");
    }
    ExitCode::SUCCESS
}
