//! The VLA latency table ([`m2tok_benches::latency`]) as a program.

fn main() {
    m2tok_benches::latency::run(std::env::args().skip(1).collect());
}
