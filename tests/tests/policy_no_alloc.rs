//! The VLA policy step and the robot output tick allocate nothing after start-up: a
//! counting global allocator watches many steps and ticks (one test in this binary, so no
//! other test's allocations are counted).

use m2tok_runtime::vla::{Observation, Policy, PolicyOptions};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla};
use m2tok_weights::ModelFile;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn policy_steps_do_not_allocate() {
    let d = temp_dir("policy-no-alloc");
    for (name, types) in [
        ("f32", vec![]),
        ("q8", vec!["vision=bf16", "lm=q8_0", "embed=q8_0"]),
    ] {
        let path = tiny_vla(&d, name, &types);
        let file = ModelFile::open(&path).unwrap();
        for amx in [false, true] {
            let opts = PolicyOptions {
                frame_width: FRAME.0,
                frame_height: FRAME.1,
                threads: 2,
                amx,
                ..PolicyOptions::default()
            };
            let mut p = Policy::load(&file, opts).unwrap();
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
            let before = ALLOCS.load(Ordering::SeqCst);
            for i in 0..40 {
                step(&mut p, i, &mut chunk);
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
            let after = ALLOCS.load(Ordering::SeqCst);
            assert_eq!(
                after - before,
                0,
                "{name} (AMX {amx}): allocations in 40 steps"
            );
        }
    }
}
