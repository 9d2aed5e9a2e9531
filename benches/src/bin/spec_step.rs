//! Whole policy steps with speculative decoding ([`m2tok_benches::spec_step`]) as a program.

fn main() -> std::process::ExitCode {
    m2tok_benches::spec_step::main()
}
