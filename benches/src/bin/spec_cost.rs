//! The verify-pass cost curve ([`m2tok_benches::spec_cost`]) as a program.

fn main() -> std::process::ExitCode {
    m2tok_benches::spec_cost::main()
}
