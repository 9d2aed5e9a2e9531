//! The kernel table ([`m2tok_benches::kernel_table`]) as a program.

fn main() -> std::process::ExitCode {
    m2tok_benches::kernel_table::main()
}
