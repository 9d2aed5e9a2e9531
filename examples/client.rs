//! A minimal daemon client: connect as the arm's owner, publish observations, read the
//! chunks that answer them and the daemon's health.
//!
//! Start a daemon first (`target/release/m2tokd CONFIG`; `tools/demo.sh` does it with
//! the demo model), then `cargo run --release -p m2tok-examples --example client [PREFIX]`
//! (PREFIX defaults to the daemon's, `m2tok`).

use m2tok_client::{Client, ClientError};
use std::time::Duration;

fn main() -> Result<(), ClientError> {
    let prefix = std::env::args().nth(1).unwrap_or_else(|| "m2tok".into());
    let mut client = Client::connect(&prefix)?;
    for step in 0..5 {
        let seq = client.send_observation(|msg| {
            let (w, h) = (64, 48);
            msg.frame_width = w;
            msg.frame_height = h;
            msg.qpos = [0.0; 14];
            msg.frame[..(w * h * 3) as usize].fill(128);
            let text = b"pick up the cube";
            msg.instruction[..text.len()].copy_from_slice(text);
            msg.instruction_len = text.len() as u32;
        })?;
        let chunk = client.wait_chunk(seq, Duration::from_secs(30))?;
        if chunk.error != 0 {
            println!("step {step}: error code {}", chunk.error);
            continue;
        }
        let latency_ms = (chunk.published_ns - chunk.obs_capture_ns) as f64 / 1e6;
        println!(
            "step {step}: chunk for observation {} after {latency_ms:.1} ms, first target {:.3?}",
            chunk.obs_seq, chunk.actions[0]
        );
    }
    if let Some(h) = client.health()? {
        println!("daemon state {} (see m2tok_client::msg::state)", h.state);
    }
    Ok(())
}
