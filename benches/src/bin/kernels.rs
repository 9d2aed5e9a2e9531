//! The kernel table ([`m2tok_benches::kernel_table`]) as a program.

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    m2tok_benches::kernel_table::run(&args);
}
