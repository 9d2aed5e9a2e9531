//! `m2tokd`: the policy daemon, launched beside the robot driver.
//!
//! usage: m2tokd CONFIG.json      (see runtime/src/daemon/config.rs; `{"model": "vla.gguf"}`
//!                                 is a complete config for a simulated robot)
//! Stops on SIGINT/SIGTERM, then prints the control-tick lateness percentiles.

use m2tok_runtime::daemon::{self, config::DaemonConfig};
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;

fn main() -> ExitCode {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: m2tokd CONFIG.json");
        return ExitCode::FAILURE;
    };
    let cfg = match std::fs::read_to_string(&path)
        .map_err(|e| format!("{path}: {e}"))
        .and_then(|t| DaemonConfig::from_json(&t))
    {
        Ok(c) => c,
        Err(e) => {
            eprintln!("m2tokd: {e}");
            return ExitCode::FAILURE;
        }
    };
    let stop = AtomicBool::new(false);
    match daemon::run(&cfg, &stop) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("m2tokd: {e}");
            ExitCode::FAILURE
        }
    }
}
