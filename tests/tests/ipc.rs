//! The client API over real iceoryx2 shared memory: an absent daemon is a clear error, an
//! observation written in place arrives intact at a daemon-side subscriber, the chunk comes
//! back, and a chunk with another layout is refused.

use iceoryx2::prelude::*;
use m2tok_client::msg::{CHUNK_STEPS, JOINTS};
use m2tok_client::{ChunkMsg, Client, ClientError, Header, Kind, ObservationMsg, service_names};
use std::time::Duration;

fn prefix(name: &str) -> String {
    format!("m2tok-test-{}-{name}", std::process::id())
}

#[test]
fn connecting_without_a_daemon_is_a_clear_error() {
    match Client::connect(&prefix("absent")) {
        Err(ClientError::DaemonAbsent(s)) => assert!(s.ends_with("/observation")),
        Err(e) => panic!("expected DaemonAbsent, got {e}"),
        Ok(_) => panic!("connected to nothing"),
    }
}

#[test]
fn observation_in_and_chunk_out_through_shared_memory() {
    let p = prefix("roundtrip");
    let [obs_name, chunk_name, _] = service_names(&p);
    // The daemon's side: create both services.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let obs = node
        .service_builder(&obs_name.as_str().try_into().unwrap())
        .publish_subscribe::<ObservationMsg>()
        .open_or_create()
        .unwrap();
    let chunk = node
        .service_builder(&chunk_name.as_str().try_into().unwrap())
        .publish_subscribe::<ChunkMsg>()
        .open_or_create()
        .unwrap();
    let sub = obs.subscriber_builder().create().unwrap();
    let publ = chunk.publisher_builder().create().unwrap();

    let mut client = Client::connect(&p).unwrap();
    let seq = client
        .send_observation(|m| {
            m.frame_width = 64;
            m.frame_height = 48;
            m.qpos = [0.25; JOINTS];
            let text = b"pick up the cube";
            m.instruction[..text.len()].copy_from_slice(text);
            m.instruction_len = text.len() as u32;
            for (i, b) in m.frame[..64 * 48 * 3].iter_mut().enumerate() {
                *b = (i % 251) as u8;
            }
        })
        .unwrap();
    assert_eq!(seq, 1);
    let got = loop {
        if let Some(s) = sub.receive().unwrap() {
            break *s.payload();
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    let (frame, text) = got.validate().unwrap();
    assert_eq!(
        (got.seq, text, frame.len()),
        (1, "pick up the cube", 64 * 48 * 3)
    );
    assert!(frame.iter().enumerate().all(|(i, &b)| b == (i % 251) as u8));
    assert!(got.capture_ns > 0);

    // A chunk with another layout version is refused by the client.
    let mut bad = publ.loan_uninit().unwrap();
    let mut c = ChunkMsg {
        header: Header::new(Kind::Chunk, ChunkMsg::SIZE),
        error: 0,
        obs_seq: 1,
        obs_capture_ns: got.capture_ns,
        received_ns: 0,
        published_ns: 0,
        stage_us: [0.0; 7],
        actions: [[0.5; JOINTS]; CHUNK_STEPS],
    };
    c.header.version += 1;
    bad.payload_mut().write(c);
    // SAFETY: the payload was written just above.
    unsafe { bad.assume_init() }.send().unwrap();
    assert!(matches!(client.latest_chunk(), Err(ClientError::Layout(_))));

    c.header = Header::new(Kind::Chunk, ChunkMsg::SIZE);
    publ.send_copy(c).unwrap();
    let back = client.wait_chunk(seq, Duration::from_secs(2)).unwrap();
    assert_eq!(back.obs_seq, 1);
    assert_eq!(back.actions[7][13], 0.5);
    assert!(matches!(
        client.wait_chunk(seq + 1, Duration::from_millis(20)),
        Err(ClientError::Timeout { .. })
    ));
}
