//! The latency table ([`m2tok_benches::latency`]) as a program.

fn main() -> std::process::ExitCode {
    m2tok_benches::latency::main()
}
