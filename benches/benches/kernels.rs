//! `cargo bench`: the kernel table in its quick form (each row verified against its
//! scalar twin, then timed), printed to stdout.

fn main() {
    m2tok_benches::kernel_table::run(&["--quick".to_string()]);
}
