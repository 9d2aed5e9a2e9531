//! `m2tok-layout` follows the command-line conventions of `m2tok_weights::cli`.

#[test]
fn m2tok_layout_follows_the_conventions() {
    m2tok_weights::cli::check_conventions(
        std::path::Path::new(env!("CARGO_BIN_EXE_m2tok-layout")),
        &[],
        &[],
    )
    .unwrap_or_else(|e| panic!("{e}"));
}
