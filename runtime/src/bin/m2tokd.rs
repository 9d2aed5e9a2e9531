//! `m2tokd`: the policy daemon, launched beside the robot driver.
//!
//! usage: m2tokd CONFIG.json      (see runtime/src/daemon/config.rs; `{"model": "vla.gguf"}`
//!                                 is a complete config for a simulated robot)
//! Stops on SIGINT/SIGTERM, then prints the control-tick lateness percentiles.

use m2tok_runtime::daemon::{self, DaemonError, config::DaemonConfig};
use m2tok_weights::cli::{self, Command, Parser, UsageError};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by SIGINT/SIGTERM; the daemon's loops check it.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

const USAGE: &str = "usage: m2tokd CONFIG.json
  serves the policy in the config's model file to robot processes over shared memory and
  drives the configured arms (runtime/src/daemon/config.rs documents every key;
  {\"model\": \"vla.gguf\"} is a complete config for a simulated robot). Stops on SIGINT or SIGTERM.
logging: RUST_LOG=LEVEL[,TARGET=LEVEL...] (default info; targets m2tokd, iceoryx2),
  one timestamped line per record on stderr
exit codes: 0 stopped by a signal, 1 a failure while starting or serving, 2 a usage error,
  70 the model file's memory failed (SIGBUS), 78 a bad configuration
  m2tokd --help";

fn parse(p: &mut Parser) -> Result<Command<String>, UsageError> {
    cli::one_positional(p, "CONFIG.json")
}

fn serve(path: String) -> Result<(), DaemonError> {
    let config_err = |reason: String| DaemonError::Config {
        path: path.clone(),
        reason,
    };
    let text = std::fs::read_to_string(&path).map_err(|e| config_err(e.to_string()))?;
    let cfg = DaemonConfig::from_json(&text).map_err(config_err)?;
    daemon::install_fatal_signal_handlers();
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    daemon::run(&cfg, &STOP)
}

fn main() -> ExitCode {
    m2tok_runtime::logging::init();
    cli::main("m2tokd", USAGE, parse, serve)
}
