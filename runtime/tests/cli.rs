//! The runtime's programs follow the command-line conventions of `m2tok_weights::cli`:
//! `--help` exits 0, an unknown flag or a flag without its value exits 2, and no flag is
//! taken as a positional argument (`m2tokd --help` once tried to open a file of that name).

use m2tok_weights::cli::check_conventions;
use std::path::Path;
use std::process::Command;

#[test]
fn every_runtime_program_follows_the_conventions() {
    let programs: [(&str, &[&str], &[&str]); 4] = [
        (
            env!("CARGO_BIN_EXE_m2tok-policy"),
            &["bench"],
            &["--threads", "--steps", "--repeat", "--text-len"],
        ),
        (
            env!("CARGO_BIN_EXE_m2tok-tokenize"),
            &["encode"],
            &["--threads"],
        ),
        (env!("CARGO_BIN_EXE_m2tok-text"), &[], &[]),
        (env!("CARGO_BIN_EXE_m2tokd"), &[], &[]),
    ];
    let failures: Vec<String> = programs
        .iter()
        .filter_map(|(exe, prefix, flags)| check_conventions(Path::new(exe), prefix, flags).err())
        .collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

fn code(exe: &str, args: &[&str]) -> Option<i32> {
    Command::new(exe)
        .args(args)
        .output()
        .expect("run the program")
        .status
        .code()
}

#[test]
fn wrong_argument_counts_and_values_are_usage_errors() {
    let policy = env!("CARGO_BIN_EXE_m2tok-policy");
    assert_eq!(code(policy, &["bench"]), Some(2));
    assert_eq!(code(policy, &["bench", "a.gguf", "extra"]), Some(2));
    assert_eq!(
        code(policy, &["bench", "a.gguf", "--threads", "0"]),
        Some(2)
    );
    assert_eq!(code(policy, &["step", "a.gguf", "in"]), Some(2));
    let tokenize = env!("CARGO_BIN_EXE_m2tok-tokenize");
    assert_eq!(code(tokenize, &["encode", "m.gguf", "in.npy"]), Some(2));
    assert_eq!(code(tokenize, &["frobnicate", "m.gguf"]), Some(2));
    let daemon = env!("CARGO_BIN_EXE_m2tokd");
    assert_eq!(code(daemon, &[]), Some(2));
    assert_eq!(code(daemon, &["a.json", "b.json"]), Some(2));
    // A file that is not there is a bad configuration (78), not a usage error.
    assert_eq!(code(daemon, &["/nonexistent/m2tokd.json"]), Some(78));
    // A file starting with '-' is reachable after `--`.
    assert_eq!(code(daemon, &["--", "-missing.json"]), Some(78));
}
