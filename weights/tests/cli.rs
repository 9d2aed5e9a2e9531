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

/// A reader that leaves early (`m2tok-model convert ... | head -1`) must not turn finished
/// work into a panic: each command that prints a report still does its job and exits 0.
#[test]
fn a_closed_stdout_is_not_a_failure() {
    use m2tok_weights::cli::run_exe_reader_gone;
    let d = std::env::temp_dir().join(format!("m2tok-cli-pipe-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let fx = d.join("fixtures");
    let model = d.join("model.gguf");
    let (fx_s, model_s) = (fx.to_str().unwrap(), model.to_str().unwrap());
    let no_panic = |args: &[&str]| {
        let (code, err) = run_exe_reader_gone(Path::new(EXE), args).expect("run m2tok-model");
        assert!(
            code == Some(0) && !err.contains("panicked"),
            "{args:?} into a closed pipe: exit {code:?}, stderr {err}"
        );
    };
    no_panic(&["fixtures", fx_s, "3"]);
    let part = |name: &str| fx.join(name).to_str().unwrap().to_owned();
    let (m2tok, lm, vision) = (part("m2tok.safetensors"), part("lm"), part("vision"));
    let (proj, tok) = (part("projectors.safetensors"), part("tokenizer.json"));
    #[rustfmt::skip]
    let convert = ["convert", "--m2tok", &m2tok, "--lm", &lm, "--vision", &vision,
        "--projectors", &proj, "--tokenizer", &tok, "--out", model_s];
    no_panic(&convert);
    no_panic(&["verify", model_s]);
    no_panic(&["inspect", model_s]);
    // The file written while nobody read the report is whole.
    let out = Command::new(EXE)
        .args(["verify", model_s])
        .output()
        .expect("run m2tok-model");
    assert!(out.status.success(), "{out:?}");
    let _ = std::fs::remove_dir_all(&d);
}
