//! `m2tok-model` follows the command-line conventions of `m2tok_weights::cli`.

use m2tok_weights::cli::check_conventions;
use std::path::Path;
use std::process::Command;

const EXE: &str = env!("CARGO_BIN_EXE_m2tok-model");

#[test]
fn m2tok_model_follows_the_conventions() {
    check_conventions(
        Path::new(EXE),
        &["convert"],
        &["--out", "--type", "--chunk-len"],
    )
    .unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn a_bad_option_value_is_a_usage_error_not_a_failure() {
    for args in [
        &["convert", "--type", "lm=q3_k", "--m2tok", "x", "--out", "y"][..],
        &[
            "convert",
            "--chunk-len",
            "eight",
            "--m2tok",
            "x",
            "--out",
            "y",
        ],
        &["convert", "--m2tok", "x"],
        &["inspect"],
        &["inspect", "a.gguf", "b.gguf"],
        &["verify", "--out", "x.gguf", "a.gguf"],
        &["no-such-command"],
    ] {
        let out = Command::new(EXE)
            .args(args)
            .output()
            .expect("run m2tok-model");
        assert_eq!(out.status.code(), Some(2), "{args:?}: {out:?}");
    }
    // A missing input file is a failure of the run (1), not of the command line.
    let out = Command::new(EXE)
        .args(["inspect", "/nonexistent/model.gguf"])
        .output()
        .expect("run m2tok-model");
    assert_eq!(out.status.code(), Some(1), "{out:?}");
}
