//! Examples of the runtime's API; see `one_step.rs` and `client.rs` beside this file:
//!
//! - `cargo run --release -p m2tok-examples --example one_step [MODEL.gguf]`
//! - `cargo run --release -p m2tok-examples --example client [PREFIX]` (with `m2tokd` running)
