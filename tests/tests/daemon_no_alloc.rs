//! The daemon's two loops allocate nothing after start-up: a counting global allocator
//! watches many observation → chunk cycles of the inference loop (good and refused
//! observations, idle polls) and many control ticks, over real iceoryx2 shared memory with
//! a client in this process. The client's own calls happen outside the counted windows
//! (it is another process in real use); one test in this binary, so no other test's
//! allocations are counted.

use m2tok_client::msg::MAX_CHUNK_STEPS;
use m2tok_client::{Client, ObservationMsg, monotonic_ns};
use m2tok_runtime::daemon::config::DaemonConfig;
use m2tok_runtime::daemon::control::ControlLoop;
use m2tok_runtime::daemon::inference::{Cycle, InferenceLoop};
use m2tok_runtime::daemon::{Shared, error_code, load_policy};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla};
use m2tok_weights::ModelFile;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

#[global_allocator]
static GLOBAL: m2tok_tests::Counting = m2tok_tests::Counting;

#[test]
fn daemon_cycles_and_ticks_do_not_allocate() {
    m2tok_tests::assert_counting();
    let d = temp_dir("daemon-no-alloc");
    // The second case also plays its chunks by temporal ensembling (a ring of chunks).
    for (name, types, amx, overlap) in [
        ("f32", vec![], false, "switch"),
        (
            "q8",
            vec!["vision=bf16", "lm=q8_0", "embed=q8_0"],
            true,
            "ensemble",
        ),
    ] {
        let model = tiny_vla(&d, name, &types);
        let prefix = format!("m2tok-noalloc-{}-{name}", std::process::id());
        let cfg = DaemonConfig::from_json(&format!(
            r#"{{"model": "{}", "prefix": "{prefix}", "control_hz": 50, "frame_width": {}, "frame_height": {},
                "threads": 2, "amx": {amx}, "deadline_ms": 5000, "stale_ms": 5000, "stall_ms": 10000,
                "overlap": "{overlap}"}}"#,
            model.display(),
            FRAME.0,
            FRAME.1
        ))
        .unwrap();
        let file = ModelFile::open(&model).unwrap();
        let shared = Shared::new();
        let mut ctl = ControlLoop::open(&cfg, shared.clone(), monotonic_ns()).unwrap();
        let (policy, tokenizer) = load_policy(&cfg, &file).unwrap();
        let mut inf = InferenceLoop::open(&cfg, policy, tokenizer, shared.clone()).unwrap();
        if amx {
            assert_eq!(
                inf.uses_amx(),
                m2tok_kernels::cpu::require("amx", m2tok_kernels::matmul::amx::is_available()),
                "the AMX case runs AMX"
            );
        }
        let mut client = Client::connect(&prefix).unwrap();

        let obs: Vec<_> = (0..3).map(|i| observation(40 + i, 0)).collect();
        let send_text = |client: &mut Client, i: usize, nan: bool, text: &str| {
            let (frame, qpos, _) = &obs[i % obs.len()];
            client
                .send_observation(|m: &mut ObservationMsg| {
                    m.frame_width = FRAME.0 as u32;
                    m.frame_height = FRAME.1 as u32;
                    m.qpos.copy_from_slice(qpos);
                    if nan {
                        m.qpos[3] = f32::NAN;
                    }
                    m.instruction[..text.len()].copy_from_slice(text.as_bytes());
                    m.instruction_len = text.len() as u32;
                    m.frame[..frame.len()].copy_from_slice(frame);
                })
                .unwrap()
        };
        let send =
            |client: &mut Client, i: usize, nan: bool| send_text(client, i, nan, "fold the towel");
        // Warm-up: the first instruction is tokenized, the first notify connects the
        // event's listeners, the first ticks take a chunk.
        for i in 0..2 {
            let seq = send(&mut client, i, false);
            assert_eq!(
                inf.cycle(),
                Cycle::Served {
                    obs_seq: seq,
                    error: 0
                }
            );
            ctl.tick(monotonic_ns());
            client.wait_chunk(seq, Duration::from_secs(5)).unwrap();
        }

        // The real control loop, sleeping to its deadlines, for ~0.6 s (first, while its
        // tick count is behind the clock as in a daemon that just started).
        let mut counted = 0;
        let done = AtomicBool::new(false);
        let ticks_before = ctl.ticks();
        std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(Duration::from_millis(600));
                done.store(true, Ordering::Relaxed);
            });
            std::thread::sleep(Duration::from_millis(5));
            let before = m2tok_tests::allocations();
            ctl.run(&done);
            counted += m2tok_tests::allocations() - before;
        });
        assert!(
            ctl.ticks() - ticks_before >= 20,
            "{} ticks",
            ctl.ticks() - ticks_before
        );
        let mut took = 0;
        let too_late_before = shared.delay_histogram()[MAX_CHUNK_STEPS];
        for i in 0..60 {
            let nan = i % 7 == 3;
            let seq = send(&mut client, i, nan);
            let before = m2tok_tests::allocations();
            inf.wait_for_observation(Duration::from_millis(50));
            let served = inf.cycle();
            let idle = inf.cycle();
            inf.wait_for_observation(Duration::from_micros(100));
            for _ in 0..4 {
                took += ctl.tick(monotonic_ns()).took_chunk as usize;
            }
            counted += m2tok_tests::allocations() - before;
            let want = if nan { error_code::BAD_INPUT } else { 0 };
            assert_eq!(
                (served, idle),
                (
                    Cycle::Served {
                        obs_seq: seq,
                        error: want
                    },
                    Cycle::Idle
                )
            );
            let c = client.wait_chunk(seq, Duration::from_secs(5)).unwrap();
            assert_eq!((c.obs_seq, c.error), (seq, want));
            assert!(c.actions.iter().flatten().all(|v| v.is_finite()));
        }
        // Every good chunk reaches the control loop: played, or counted as too late to
        // play when this shared machine delayed a cycle past the chunk's 8 actions (the
        // histogram's last bin, MAX_CHUNK_STEPS, counts those).
        let too_late = shared.delay_histogram()[MAX_CHUNK_STEPS] - too_late_before;
        assert_eq!(
            took as u64 + too_late,
            60 - 9,
            "{name}: health {:?}",
            client.health()
        );

        // A new instruction: the one cycle that tokenizes it allocates (the tokenizer's
        // pre-split and merges, documented in the README); the cycles after it with the
        // same text allocate nothing again.
        let mut changed = 0;
        for (i, text) in ["put the cube in the bowl"; 4].iter().enumerate() {
            let seq = send_text(&mut client, i, false, text);
            inf.wait_for_observation(Duration::from_millis(50));
            let before = m2tok_tests::allocations();
            let served = inf.cycle();
            let n = m2tok_tests::allocations() - before;
            assert_eq!(
                served,
                Cycle::Served {
                    obs_seq: seq,
                    error: 0
                }
            );
            client.wait_chunk(seq, Duration::from_secs(5)).unwrap();
            if i == 0 {
                changed = n;
            } else {
                counted += n;
            }
        }
        assert!(
            changed > 0,
            "re-tokenizing allocates: this count must see it"
        );
        eprintln!("{name}: {changed} allocations in the cycle whose instruction changed");

        // An e-stop request and its reset, each taken by a counted tick.
        let mut counted_tick = |ctl: &mut ControlLoop| {
            std::thread::sleep(Duration::from_millis(5));
            let before = m2tok_tests::allocations();
            let r = ctl.tick(monotonic_ns());
            counted += m2tok_tests::allocations() - before;
            r
        };
        client.estop().unwrap();
        let stopped = counted_tick(&mut ctl);
        assert_eq!(stopped.state, m2tok_client::msg::state::ESTOPPED);
        client.reset_estop().unwrap();
        let resumed = counted_tick(&mut ctl);
        assert_ne!(resumed.state, m2tok_client::msg::state::ESTOPPED);

        let h = client.health().unwrap().expect("health written");
        assert_eq!(h.heartbeat, ctl.ticks());
        assert_eq!((h.steps, h.bad_inputs), (2 + 60 - 9 + 4, 9));
        assert_eq!(
            counted, 0,
            "{name}: allocations in the loops after start-up"
        );
    }
}
