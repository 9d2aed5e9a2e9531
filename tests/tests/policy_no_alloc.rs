//! The VLA policy step and the robot output tick allocate nothing after start-up: a
//! counting global allocator watches many steps and ticks (one test in this binary, so no
//! other test's allocations are counted).

use m2tok_runtime::vla::{Drafter, Observation, Policy, PolicyOptions};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla_with};
use m2tok_weights::{DecodeMode, ModelFile};

#[global_allocator]
static GLOBAL: m2tok_tests::Counting = m2tok_tests::Counting;

#[test]
fn policy_steps_do_not_allocate() {
    m2tok_tests::assert_counting();
    let d = temp_dir("policy-no-alloc");
    for (name, types, decode) in [
        ("f32", vec![], DecodeMode::Autoregressive),
        (
            "q8",
            vec!["vision=bf16", "lm=q8_0", "embed=q8_0"],
            DecodeMode::Autoregressive,
        ),
        (
            "q8 all",
            vec!["all=q8_0", "m2tok=f32"],
            DecodeMode::Autoregressive,
        ),
        // One LM pass over the whole answer block (bidirectional attention).
        (
            "q8 parallel",
            vec!["lm=q8_0", "embed=q8_0"],
            DecodeMode::Parallel,
        ),
    ] {
        let path = tiny_vla_with(&d, name, &types, 8, decode);
        let file = ModelFile::open(&path).unwrap();
        // int8 activations only matter for the quantized files (on every vector
        // instruction set); the last case forces them for many-row products too.
        // The last case decodes speculatively (the previous answer as the draft, and a
        // caller's draft through `step_with_draft`): verify passes allocate nothing either.
        // One case runs the BF16 products (the vision tower of "q8") on AVX-512 BF16.
        for (amx, bf16_dot, int8, many_rows, drafter) in [
            (false, false, false, None, Drafter::Off),
            (true, false, false, None, Drafter::Off),
            (false, true, true, None, Drafter::Off),
            (false, false, true, None, Drafter::Off),
            (false, false, true, Some(true), Drafter::Off),
            (false, false, true, None, Drafter::PreviousAnswer),
            (false, false, true, None, Drafter::Jacobi),
        ] {
            let opts = PolicyOptions {
                frame_width: FRAME.0,
                frame_height: FRAME.1,
                threads: 2,
                amx,
                bf16_dot,
                int8_activations: int8,
                int8_many_rows: many_rows,
                drafter,
                ..PolicyOptions::default()
            };
            let mut p = Policy::load(&file, opts).unwrap();
            // The counted steps run the paths they are named for.
            if amx {
                assert_eq!(
                    p.uses_amx(),
                    m2tok_kernels::cpu::require("amx", m2tok_kernels::matmul::amx::is_available())
                );
            }
            if bf16_dot {
                assert_eq!(
                    p.uses_bf16_dot(),
                    m2tok_kernels::cpu::require(
                        "bf16",
                        m2tok_kernels::matmul::bf16dot::is_available(m2tok_kernels::Isa::detect())
                    )
                );
            }
            if int8 {
                assert_eq!(
                    p.uses_int8(),
                    m2tok_kernels::matmul::int8::has_vector_kernel(m2tok_kernels::Isa::detect())
                );
                if many_rows == Some(true) {
                    assert_eq!(p.uses_int8_many_rows(), p.uses_int8());
                }
            }
            let obs: Vec<_> = (0..4)
                .map(|i| observation(10 + i, 3 + 5 * i as usize))
                .collect();
            let mut bad_q = obs[0].1.clone();
            bad_q[2] = f32::NAN;
            let mut chunk = vec![0.0; p.chunk_len()];
            let step = |p: &mut Policy<'_>, i: usize, chunk: &mut [f32]| {
                let o = &obs[i % obs.len()];
                p.step(
                    &Observation {
                        frame: &o.0,
                        qpos: &o.1,
                        text: &o.2,
                    },
                    chunk,
                )
                .unwrap();
            };
            step(&mut p, 0, &mut chunk); // warm-up
            let draft = p.stages().unwrap().action_ids.to_vec();
            let before = m2tok_tests::allocations();
            for i in 0..40 {
                step(&mut p, i, &mut chunk);
                if drafter != Drafter::Off {
                    let o = &obs[i % obs.len()];
                    let ob = Observation {
                        frame: &o.0,
                        qpos: &o.1,
                        text: &o.2,
                    };
                    p.step_with_draft(&ob, &mut chunk, &draft, 8).unwrap();
                }
                // Refused input allocates nothing either.
                let o = &obs[0];
                let r = p.step(
                    &Observation {
                        frame: &o.0,
                        qpos: &bad_q,
                        text: &o.2,
                    },
                    &mut chunk,
                );
                assert!(r.is_err());
            }
            let after = m2tok_tests::allocations();
            assert_eq!(
                after - before,
                0,
                "{name} (AMX {amx}, int8 {int8}, many rows {many_rows:?}, {drafter:?}): allocations in 40 steps"
            );
        }
    }

    // The Piper output: safety filter + four frames per tick, feedback polling.
    let (sock, fake) = m2tok_tests::can::socket_pair();
    let mut arm = m2tok_runtime::robot::PiperArm::on_socket(
        sock,
        "pair",
        m2tok_runtime::robot::ArmLimits::piper(),
        20_000_000,
    )
    .unwrap();
    // The arm's position is reported once; it stays fresh for the whole test.
    arm.set_feedback_timeout_ns(600_000_000_000);
    assert!(m2tok_tests::can::send_feedback(
        &fake,
        &[0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5]
    ));
    std::thread::sleep(std::time::Duration::from_millis(10));
    arm.poll_feedback(m2tok_client::monotonic_ns()).unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let drain = std::thread::spawn(move || {
        use socketcan::Socket;
        let mut n = 0u64;
        loop {
            match fake.read_frame_timeout(std::time::Duration::from_millis(50)) {
                Ok(_) => n += 1,
                // Stop only once everything sent has been read.
                Err(_) if stop2.load(std::sync::atomic::Ordering::Relaxed) => return n,
                Err(_) => {}
            }
        }
    });
    let mut target = [0.0f32, 1.0, -1.0, 0.0, 0.0, 0.0, 0.5];
    arm.tick(&target, None, m2tok_client::monotonic_ns())
        .unwrap();
    let before = m2tok_tests::allocations();
    for i in 0..2000 {
        target[0] = (i as f32 * 0.01).sin();
        // A full queue (the fake falling behind on a loaded machine) is a transient,
        // reported error: wait and send the tick again.
        while let Err(e) = arm.tick(&target, None, m2tok_client::monotonic_ns()) {
            assert!(
                matches!(e, m2tok_runtime::robot::RobotError::TxFull { .. }),
                "{e}"
            );
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        arm.poll_feedback(m2tok_client::monotonic_ns()).unwrap();
        if i % 10 == 0 {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
    let after = m2tok_tests::allocations();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let received = drain.join().unwrap();
    assert_eq!(after - before, 0, "allocations in 2000 Piper ticks");
    assert!(received >= 4 * 2000, "the fake arm got {received} frames");
}
