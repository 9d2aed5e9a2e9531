//! The daemon end to end, in-process, over real iceoryx2 shared memory with the tiny
//! model: observations in, chunks out equal to the policy's own output for the same
//! observation, bad input answered with an error flag while serving goes on, a frame of
//! the wrong shape and a message of another layout refused, one owner per robot, a
//! restarted client served from seq 1, health published, clean stop.

use iceoryx2::prelude::*;
use m2tok_client::msg::JOINTS;
use m2tok_client::{Client, ClientError, Header, Kind, ObservationMsg, service_names};
use m2tok_runtime::daemon::{self, config::DaemonConfig, error_code};
use m2tok_runtime::text::TextTokenizer;
use m2tok_runtime::vla::{Observation, Policy, PolicyOptions};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla, tiny_vla_chunk};
use m2tok_weights::ModelFile;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn connect(prefix: &str) -> Client {
    let t = Instant::now();
    loop {
        match Client::connect(prefix) {
            Ok(c) => return c,
            Err(ClientError::DaemonAbsent(_)) if t.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => panic!("connect: {e}"),
        }
    }
}

/// Options of the in-process reference policy the daemon's chunks are compared with.
fn reference_options() -> PolicyOptions {
    PolicyOptions {
        frame_width: FRAME.0,
        frame_height: FRAME.1,
        threads: 1,
        ..PolicyOptions::default()
    }
}

/// A model whose tokenizer writes 16-step chunks (a longer horizon than SPEC's 8) is
/// served whole: the chunk message says 16 steps and carries the policy's 16 × 14 targets,
/// and the control loop plays the chunk (health: running, not holding for want of one).
#[test]
fn daemon_serves_a_longer_chunk_whole() {
    let d = temp_dir("daemon-long");
    let model = tiny_vla_chunk(&d, "f32", &[], 16);
    let prefix = format!("m2tok-daemon-long-{}", std::process::id());
    let cfg = DaemonConfig::from_json(&format!(
        r#"{{"model": "{}", "prefix": "{prefix}", "control_hz": 50, "frame_width": {}, "frame_height": {},
            "threads": 1, "amx": false, "deadline_ms": 5000, "stale_ms": 5000}}"#,
        model.display(),
        FRAME.0,
        FRAME.1
    ))
    .unwrap();
    let file = ModelFile::open(&model).unwrap();
    let mut policy = Policy::load(&file, reference_options()).unwrap();
    assert_eq!(policy.chunk_len(), 16 * JOINTS);
    let tok = TextTokenizer::from_model_file(&file).unwrap();
    let text = "pick up the cube";
    let ids = tok.encode(text).unwrap();
    let (frame, qpos, _) = observation(22, 0);
    let mut want = vec![0.0; policy.chunk_len()];
    let obs = Observation {
        frame: &frame,
        qpos: &qpos,
        text: &ids,
    };
    policy.step(&obs, &mut want).unwrap();
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        let daemon = s.spawn(|| daemon::run(&cfg, &stop));
        let mut client = connect(&prefix);
        let seq = client
            .send_observation(|m| {
                m.frame_width = FRAME.0 as u32;
                m.frame_height = FRAME.1 as u32;
                m.qpos.copy_from_slice(&qpos);
                m.instruction[..text.len()].copy_from_slice(text.as_bytes());
                m.instruction_len = text.len() as u32;
                m.frame[..frame.len()].copy_from_slice(&frame);
            })
            .unwrap();
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        let got: Vec<f32> = c.chunk().iter().flatten().copied().collect();
        stop_after(&stop, || {
            assert_eq!((c.error, c.steps), (0, 16));
            assert_eq!(
                got, want,
                "the daemon's 16-step chunk differs from the policy's"
            );
            assert!(c.actions[16..].iter().flatten().all(|&v| v == 0.0));
        });
        let r = daemon.join().unwrap();
        assert!(r.is_ok(), "{r:?}");
    });
}

/// Runs `body`, then stops the daemon whether or not it passed (a failed assertion would
/// otherwise leave the scope waiting for the daemon thread for ever).
fn stop_after(stop: &AtomicBool, body: impl FnOnce()) {
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(body));
    stop.store(true, Ordering::Relaxed);
    if let Err(e) = r {
        std::panic::resume_unwind(e);
    }
}

#[test]
fn daemon_serves_chunks_refuses_bad_input_and_stops() {
    let d = temp_dir("daemon");
    let model = tiny_vla(&d, "f32", &[]);
    let prefix = format!("m2tok-daemon-test-{}", std::process::id());
    let cfg = DaemonConfig::from_json(&format!(
        r#"{{"model": "{}", "prefix": "{prefix}", "control_hz": 100, "frame_width": {}, "frame_height": {},
            "threads": 1, "amx": false, "deadline_ms": 5000, "stale_ms": 5000, "drafter": "previous"}}"#,
        model.display(),
        FRAME.0,
        FRAME.1
    ))
    .unwrap();
    let stop = AtomicBool::new(false);
    /// Stops the daemon when the test body ends, also by a failed assertion (the scope
    /// would otherwise wait for the daemon thread for ever).
    struct StopOnDrop<'a>(&'a AtomicBool);
    impl Drop for StopOnDrop<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
    std::thread::scope(|s| {
        let daemon = s.spawn(|| daemon::run(&cfg, &stop));
        let _stop = StopOnDrop(&stop);
        let mut client = connect(&prefix);

        // The reference: the same policy in this process, decoding plainly (the daemon
        // drafts from its previous answer: exact, so the chunks must still be equal).
        let file = ModelFile::open(&model).unwrap();
        let mut policy = Policy::load(&file, reference_options()).unwrap();
        let tok = TextTokenizer::from_model_file(&file).unwrap();
        let text = "pick up the cube";
        let ids = tok.encode(text).unwrap();
        let (frame, qpos, _) = observation(21, 0);
        let mut want = vec![0.0; policy.chunk_len()];
        let plain = policy
            .step(
                &Observation {
                    frame: &frame,
                    qpos: &qpos,
                    text: &ids,
                },
                &mut want,
            )
            .unwrap();
        let plain_passes = plain.times.decode_passes as u64;
        assert!(plain_passes > 1 && plain.spec.drafted == 0);

        let fill = |m: &mut ObservationMsg, q: &[f32]| {
            m.frame_width = FRAME.0 as u32;
            m.frame_height = FRAME.1 as u32;
            m.qpos.copy_from_slice(q);
            m.instruction[..text.len()].copy_from_slice(text.as_bytes());
            m.instruction_len = text.len() as u32;
            m.frame[..frame.len()].copy_from_slice(&frame);
        };
        let seq = client.send_observation(|m| fill(m, &qpos)).unwrap();
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        assert_eq!(c.error, 0);
        let got: Vec<f32> = c.chunk().iter().flatten().copied().collect();
        assert_eq!(c.steps as usize * 14, want.len(), "the chunk's step count");
        assert_eq!(got, want, "the daemon's chunk differs from the policy's");
        assert!(c.stage_us[6] > 0.0 && c.published_ns >= c.received_ns);

        // NaN joints: an error chunk, and the daemon keeps serving.
        let mut bad = qpos.clone();
        bad[4] = f32::NAN;
        let seq = client.send_observation(|m| fill(m, &bad)).unwrap();
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        assert_eq!(c.error, error_code::BAD_INPUT);
        let seq = client.send_observation(|m| fill(m, &qpos)).unwrap();
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        assert_eq!((c.error, c.actions[0][0]), (0, want[0]));

        // A frame larger than the message allows: refused as a bad message.
        let seq = client
            .send_observation(|m| {
                fill(m, &qpos);
                m.frame_width = 10_000;
            })
            .unwrap();
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        assert_eq!(c.error, error_code::BAD_MESSAGE);

        // A frame of the right byte count but the wrong shape (transposed, re-cut) is
        // refused, not served as a scrambled image.
        for (w, h) in [(FRAME.1, FRAME.0), (FRAME.0 * 2, FRAME.1 / 2)] {
            let seq = client
                .send_observation(|m| {
                    fill(m, &qpos);
                    m.frame_width = w as u32;
                    m.frame_height = h as u32;
                })
                .unwrap();
            let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
            assert_eq!(c.error, error_code::WRONG_FRAME_SIZE, "{w}×{h}");
        }

        // One robot, one owner: a second client is refused with a clear error; a reader
        // (a monitor, an e-stop button) is not.
        match Client::connect(&prefix) {
            Err(ClientError::OwnerTaken(p)) => assert_eq!(p, prefix),
            Err(e) => panic!("expected OwnerTaken, got {e}"),
            Ok(_) => panic!("a second owner was let in"),
        }
        let mut reader = Client::connect_reader(&prefix).unwrap();
        assert!(reader.send_observation(|_| {}).is_err());

        // The owner goes away; a publisher with another layout version takes the free
        // slot: its message is refused too.
        let old_session = client.session();
        drop(client);
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let names = service_names(&prefix);
        let svc = node
            .service_builder(&names.observation.as_str().try_into().unwrap())
            .publish_subscribe::<ObservationMsg>()
            .open()
            .unwrap();
        let raw = svc.publisher_builder().create().unwrap();
        let mut smp = raw.loan_uninit().unwrap();
        // SAFETY: all-zero bytes are a valid ObservationMsg.
        let mut smp = unsafe {
            std::ptr::write_bytes(smp.payload_mut().as_mut_ptr(), 0, 1);
            smp.assume_init()
        };
        let m = smp.payload_mut();
        fill(m, &qpos);
        m.seq = 1000;
        m.header = Header::new(Kind::Observation, ObservationMsg::SIZE);
        m.header.version += 1;
        smp.send().unwrap();
        let c = reader.wait_chunk(1000, Duration::from_secs(20)).unwrap();
        assert_eq!(c.error, error_code::BAD_MESSAGE);
        drop(raw);

        // A restarted client counts from seq 1 again in a new session, and is served
        // (its chunks are not taken for older ones than the last client's seq 7).
        let mut client = connect(&prefix);
        assert_ne!(client.session(), old_session);
        let seq = client.send_observation(|m| fill(m, &qpos)).unwrap();
        assert_eq!(seq, 1);
        let c = client.wait_chunk(seq, Duration::from_secs(20)).unwrap();
        assert_eq!((c.error, c.session, c.obs_seq), (0, client.session(), 1));
        assert_eq!(c.actions[0][0], want[0]);
        let t = Instant::now();
        loop {
            let h = client.health().unwrap().unwrap();
            if h.session == client.session() {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "the new session never plays: {h:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }

        // Health: heartbeats advance, steps and refusals are counted.
        let t = Instant::now();
        let mut beats: Vec<m2tok_client::HealthMsg> = Vec::new();
        while beats.len() < 3 && t.elapsed() < Duration::from_secs(10) {
            if let Some(h) = client.health().unwrap()
                && beats.last().is_none_or(|b| b.heartbeat < h.heartbeat)
            {
                beats.push(h);
            }
            std::thread::sleep(Duration::from_millis(15));
        }
        assert!(beats.len() >= 2 && beats[1].heartbeat > beats[0].heartbeat);
        let last = beats.last().unwrap();
        assert!(last.steps >= 3 && last.bad_inputs >= 5, "{last:?}");
        // The same observation again and again: from the second step on, the previous
        // answer is the exact draft, so drafts are accepted and steps take fewer passes
        // than plain decoding's.
        assert!(
            last.accepted_tokens > 0 && last.accepted_tokens <= last.drafted_tokens,
            "{last:?}"
        );
        assert!(
            last.decode_passes > 0 && last.decode_passes < last.steps * plain_passes,
            "{} passes in {} steps; plain decoding takes {plain_passes} per step",
            last.decode_passes,
            last.steps
        );

        // A second daemon on the same prefix is refused with a clear error.
        match daemon::run(&cfg, &AtomicBool::new(true)) {
            Err(daemon::DaemonError::PrefixTaken { .. }) => {}
            other => panic!("expected PrefixTaken, got {other:?}"),
        }
        let _ = JOINTS;

        stop.store(true, Ordering::Relaxed);
        daemon.join().unwrap().unwrap();
    });
}
