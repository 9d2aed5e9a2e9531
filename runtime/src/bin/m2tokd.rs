//! `m2tokd`: the policy daemon, launched beside the robot driver.
//!
//! usage: m2tokd CONFIG.json      (see runtime/src/daemon/config.rs; `{"model": "vla.gguf"}`
//!                                 is a complete config for a simulated robot)
//! Stops on SIGINT/SIGTERM, then prints the control-tick lateness percentiles.

use m2tok_runtime::daemon::{self, config::DaemonConfig};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by SIGINT/SIGTERM; the daemon's loops check it.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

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
    daemon::install_fatal_signal_handlers();
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    match daemon::run(&cfg, &STOP) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("m2tokd: {e}");
            ExitCode::FAILURE
        }
    }
}
