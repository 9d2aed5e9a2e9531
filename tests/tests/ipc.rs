//! The client API over real iceoryx2 shared memory: an absent daemon is a clear error, an
//! observation written in place arrives intact at a daemon-side subscriber, the chunk comes
//! back, and a chunk with another layout is refused.

use iceoryx2::prelude::*;
use m2tok_client::msg::{JOINTS, MAX_CHUNK_STEPS};
use m2tok_client::{
    ChunkMsg, Client, ClientError, ENTRY_KEY, Header, HealthMsg, Kind, ObservationMsg,
    service_names,
};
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
    let names = service_names(&p);
    let name = |n: &str| -> ServiceName { n.try_into().unwrap() };
    let chunk0 = ChunkMsg::empty();
    // The daemon's side: the observation service, the chunk and health boards, the event.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let obs = node
        .service_builder(&name(&names.observation))
        .publish_subscribe::<ObservationMsg>()
        .open_or_create()
        .unwrap();
    let sub = obs.subscriber_builder().create().unwrap();
    let chunk_board = node
        .service_builder(&name(&names.chunk))
        .blackboard_creator::<u64>()
        .add::<ChunkMsg>(ENTRY_KEY, chunk0)
        .create()
        .unwrap();
    // SAFETY: all-zero bytes are a valid HealthMsg (the client reads it as "no health yet").
    let health0: HealthMsg = unsafe { std::mem::zeroed() };
    let _health_board = node
        .service_builder(&name(&names.health))
        .blackboard_creator::<u64>()
        .add::<HealthMsg>(ENTRY_KEY, health0)
        .create()
        .unwrap();
    let ready = node
        .service_builder(&name(&names.chunk_ready))
        .event()
        .open_or_create()
        .unwrap()
        .notifier_builder()
        .create()
        .unwrap();
    let obs_ready = node
        .service_builder(&name(&names.observation_ready))
        .event()
        .open_or_create()
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    let _command = node
        .service_builder(&name(&names.command))
        .event()
        .open_or_create()
        .unwrap();
    let writer = chunk_board.writer_builder().create().unwrap();
    let entry = writer.entry::<ChunkMsg>(&ENTRY_KEY).unwrap();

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
    // The client announced it.
    assert!(
        obs_ready
            .timed_wait(|_| {}, Duration::from_secs(1))
            .unwrap()
            > 0
    );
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
    assert_eq!(got.session, client.session());

    assert_eq!(client.latest_chunk().unwrap().map(|c| c.obs_seq), None);
    assert!(client.health().unwrap().is_none());

    // A chunk with another layout version is refused by the client.
    let mut c = ChunkMsg {
        obs_seq: 1,
        session: got.session,
        obs_capture_ns: got.capture_ns,
        published_ns: 1,
        steps: 8,
        actions: [[0.5; JOINTS]; MAX_CHUNK_STEPS],
        ..chunk0
    };
    c.header.version += 1;
    entry.update_with_copy(c);
    assert!(matches!(client.latest_chunk(), Err(ClientError::Layout(_))));

    // Written in place into the board, announced by the event.
    c.header = Header::new(Kind::Chunk, ChunkMsg::SIZE);
    let mut cell = entry.loan_uninit();
    cell.value_mut().write(c);
    // SAFETY: the value was written just above.
    let entry = unsafe { cell.assume_init_and_update() };
    ready.notify().unwrap();
    let back = client.wait_chunk(seq, Duration::from_secs(2)).unwrap();
    assert_eq!((back.obs_seq, back.session), (1, client.session()));
    assert_eq!(back.actions[7][13], 0.5);
    assert!(matches!(
        client.wait_chunk(seq + 1, Duration::from_millis(20)),
        Err(ClientError::Timeout { .. })
    ));
    // Another session's chunk (a previous client's) is not this client's answer.
    entry.update_with_copy(ChunkMsg {
        obs_seq: 99,
        session: got.session ^ 1,
        ..back
    });
    assert!(matches!(
        client.wait_chunk(2, Duration::from_millis(20)),
        Err(ClientError::Timeout { .. })
    ));
}
