//! The bench programs follow the command-line conventions of `m2tok_weights::cli`.

use m2tok_weights::cli::check_conventions;
use std::path::Path;

#[test]
fn bench_programs_follow_the_conventions() {
    check_conventions(
        Path::new(env!("CARGO_BIN_EXE_kernels")),
        &["--quick"],
        &["--out", "--only"],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    check_conventions(
        Path::new(env!("CARGO_BIN_EXE_vla_latency")),
        &[],
        &["--model", "--steps", "--out"],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    check_conventions(
        Path::new(env!("CARGO_BIN_EXE_spec_cost")),
        &[],
        &["--model", "--max-k", "--reps", "--out"],
    )
    .unwrap_or_else(|e| panic!("{e}"));
    check_conventions(
        Path::new(env!("CARGO_BIN_EXE_spec_step")),
        &[],
        &["--model", "--accept", "--steps", "--max-draft", "--out"],
    )
    .unwrap_or_else(|e| panic!("{e}"));
}
