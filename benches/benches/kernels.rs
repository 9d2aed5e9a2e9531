//! `cargo bench`: the kernel table in its quick form (each row verified against its
//! scalar twin, then timed), printed to stdout.

fn main() -> std::process::ExitCode {
    m2tok_benches::kernel_table::main_with_args(["--quick"])
}
