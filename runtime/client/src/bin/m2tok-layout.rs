//! `m2tok-layout`: prints every message field's offset and size as JSON lines, for the
//! test that the Python client's ctypes mirror matches the Rust layout exactly.

fn main() {
    for (name, offset, size) in m2tok_client::msg::layout_table() {
        println!("{{\"field\": \"{name}\", \"offset\": {offset}, \"size\": {size}}}");
    }
    println!(
        "{{\"field\": \"version\", \"offset\": {}, \"size\": 0}}",
        m2tok_client::msg::LAYOUT_VERSION
    );
}
