//! The VLA policy on a converted tiny model: every weight-type combination runs, steps
//! are deterministic, the text-prefix cache changes no output, long instructions are
//! truncated, and bad input is refused with the policy left usable.

use m2tok_runtime::RuntimeError;
use m2tok_runtime::vla::Drafter;
use m2tok_runtime::vla::{Observation, Policy, PolicyOptions};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla, tiny_vla_chunk, tiny_vla_with};
use m2tok_weights::{DecodeMode, ModelFile};

fn options(reuse: bool) -> PolicyOptions {
    PolicyOptions {
        frame_width: FRAME.0,
        frame_height: FRAME.1,
        threads: 2,
        reuse_text_prefix: reuse,
        ..PolicyOptions::default()
    }
}

fn run(policy: &mut Policy<'_>, obs: &(Vec<u8>, Vec<f32>, Vec<u32>)) -> Vec<f32> {
    let mut chunk = vec![0.0; policy.chunk_len()];
    policy
        .step(
            &Observation {
                frame: &obs.0,
                qpos: &obs.1,
                text: &obs.2,
            },
            &mut chunk,
        )
        .expect("a valid observation");
    chunk
}

/// Action ids of the first stages' decode for observations `0..n` (seeds 100..).
fn action_ids(p: &mut Policy<'_>, n: u64) -> Vec<u32> {
    (0..n)
        .flat_map(|i| {
            let obs = observation(100 + i, 7);
            run(p, &obs);
            p.stages().unwrap().action_ids.to_vec()
        })
        .collect()
}

#[test]
fn every_weight_type_combination_runs() {
    use m2tok_kernels::cpu::require;
    let d = temp_dir("policy-types");
    let mut reference: Vec<u32> = Vec::new();
    // Token agreement with the F32 path over 16 observations × 32 tokens (free-running
    // decode: one differing token changes the rest of its answer). Measured on this tiny
    // random model with AVX-512 and no AMX: bf16/f16 100 %, q8 99.6 %, q4 90.8 % (f32
    // and int8 activations alike); the reference comparison against PyTorch on an AMX
    // host gave q8 98 %, q4 65 % on other observations. Floors below those with room
    // for AMX's bf16 rounding of the reference itself; a wiring bug (a wrong scale,
    // swapped tensors) falls towards chance, 1/16 for 16 codes per head.
    // "q8 all" stores the vision tower and projectors as Q8_0 too, so that with int8
    // activations for many rows (forced where the default leaves them off) vision and
    // prefill run on the int8 kernels as well.
    let floors = [
        ("bf16", 0.95),
        ("f16", 0.95),
        ("q8", 0.90),
        ("q8 all", 0.90),
        ("q4", 0.55),
    ];
    for (name, types) in [
        ("f32", vec![]),
        ("bf16", vec!["all=bf16", "m2tok=f32"]),
        ("f16", vec!["all=f16", "m2tok=f32"]),
        (
            "q8",
            vec!["vision=bf16", "projector=bf16", "lm=q8_0", "embed=q8_0"],
        ),
        ("q8 all", vec!["all=q8_0", "m2tok=f32"]),
        (
            "q4",
            vec!["vision=bf16", "projector=bf16", "lm=q4_0", "embed=q4_0"],
        ),
    ] {
        let path = tiny_vla(&d, name, &types);
        let file = ModelFile::open(&path).unwrap();
        for (int8, many_rows) in [(false, None), (true, None), (true, Some(true))] {
            // Every fast path this CPU has, so that each one's agreement is checked.
            let opts = PolicyOptions {
                int8_activations: int8,
                int8_many_rows: many_rows,
                amx: true,
                bf16_dot: true,
                ..options(true)
            };
            let mut p = Policy::load(&file, opts).unwrap();
            assert_eq!(
                p.uses_int8(),
                int8 && m2tok_kernels::matmul::int8::has_vector_kernel(m2tok_kernels::Isa::detect()),
                "{name}: int8 activations in use"
            );
            let isa = m2tok_kernels::Isa::detect();
            assert_eq!(
                p.uses_int8_many_rows(),
                p.uses_int8() && many_rows.unwrap_or(m2tok_kernels::matmul::int8::gemm_pays(isa)),
                "{name}: int8 activations for many rows"
            );
            assert_eq!(
                p.uses_amx(),
                require("amx", m2tok_kernels::matmul::amx::is_available()),
                "{name}: AMX in use"
            );
            assert_eq!(
                p.uses_bf16_dot(),
                require("bf16", m2tok_kernels::matmul::bf16dot::is_available(isa)),
                "{name}: AVX-512 BF16 in use"
            );
            let ids = action_ids(&mut p, 16);
            if name == "f32" {
                reference = ids;
            } else {
                let same = ids.iter().zip(&reference).filter(|(a, b)| a == b).count();
                let agree = same as f64 / ids.len() as f64;
                let floor = floors.iter().find(|f| f.0 == name).unwrap().1;
                eprintln!(
                    "{name} (int8 {int8}, many rows {many_rows:?}): token agreement with F32 {:.1} %",
                    agree * 100.0
                );
                assert!(
                    agree >= floor,
                    "{name} (int8 {int8}): token agreement with the F32 path {:.1} % < {:.0} %",
                    agree * 100.0,
                    floor * 100.0
                );
            }
            let obs = observation(1, 7);
            let chunk = run(&mut p, &obs);
            assert_eq!(
                chunk,
                run(&mut p, &obs),
                "{name} (int8 {int8}): deterministic"
            );
            assert_eq!(chunk.len(), 8 * 14);
            assert!(
                chunk.iter().all(|v| v.is_finite()),
                "{name}: non-finite chunk"
            );
            let ids = p.stages().unwrap().action_ids.to_vec();
            let codes = 16u32; // tiny M²Tok
            for (slot, &id) in ids.iter().enumerate() {
                let head = slot as u32 % 8;
                assert!(
                    (head * codes..(head + 1) * codes).contains(&id),
                    "{name}: slot {slot} produced id {id} outside head {head}"
                );
            }
        }
    }
}

#[test]
fn steps_are_deterministic_and_the_prefix_cache_is_exact() {
    let d = temp_dir("policy-prefix");
    for (name, types) in [("f32", vec![]), ("bf16", vec!["all=bf16", "m2tok=f32"])] {
        prefix_cache_is_exact(&tiny_vla(&d, name, &types));
    }
}

/// The prefix-cache check on one model file, with AVX-512 BF16 on where the CPU has it
/// (its partial prefill must take the whole prefill's kernels).
fn prefix_cache_is_exact(path: &std::path::Path) {
    let file = ModelFile::open(path).unwrap();
    let opts = |reuse| PolicyOptions {
        bf16_dot: true,
        ..options(reuse)
    };
    let mut cached = Policy::load(&file, opts(true)).unwrap();
    let mut plain = Policy::load(&file, opts(false)).unwrap();
    let a = observation(2, 9);
    // Same instruction, new frame and joints: the cached policy reuses the text prefix.
    let mut b = observation(3, 9);
    b.2 = a.2.clone();
    for obs in [&a, &b, &a] {
        let x = run(&mut cached, obs);
        let y = run(&mut plain, obs);
        assert_eq!(x, y, "the text-prefix cache changed the chunk");
    }
    let mut chunk = vec![0.0; cached.chunk_len()];
    let rep = cached
        .step(
            &Observation {
                frame: &b.0,
                qpos: &b.1,
                text: &b.2,
            },
            &mut chunk,
        )
        .unwrap();
    assert!(rep.reused_text_prefix);
    assert!(rep.prefill_positions < cached.layout().prefill_len());
    // A different instruction must not reuse it.
    let c = observation(4, 9);
    let rep = cached
        .step(
            &Observation {
                frame: &c.0,
                qpos: &c.1,
                text: &c.2,
            },
            &mut chunk,
        )
        .unwrap();
    assert!(!rep.reused_text_prefix);
    assert_eq!(chunk, run(&mut plain, &c));
}

/// Weights laid out as AMX tiles at load feed the same tiles as the per-product
/// expansion, so every stage's output is bit-equal with and without the packing.
#[test]
fn amx_weights_packed_at_load_change_no_output() {
    if !m2tok_kernels::cpu::require("amx", m2tok_kernels::matmul::amx::is_available()) {
        return;
    }
    let d = temp_dir("policy-packed");
    for (name, types) in [
        ("bf16", vec!["all=bf16", "m2tok=f32"]),
        ("q8 all", vec!["all=q8_0", "m2tok=f32"]),
        (
            "q4",
            vec!["vision=bf16", "projector=bf16", "lm=q4_0", "embed=q4_0"],
        ),
    ] {
        let path = tiny_vla(&d, name, &types);
        let file = ModelFile::open(&path).unwrap();
        let load = |pack: bool| {
            let opts = PolicyOptions {
                amx: true,
                pack_amx_weights: pack,
                ..options(true)
            };
            Policy::load(&file, opts).unwrap()
        };
        let (mut packed, mut plain) = (load(true), load(false));
        assert!(packed.uses_amx() && plain.uses_amx());
        assert!(packed.packed_weight_bytes() > 0, "{name}: nothing packed");
        assert_eq!(plain.packed_weight_bytes(), 0);
        for seed in [5, 6, 7] {
            let obs = observation(seed, 4 + seed as usize);
            let a = run(&mut packed, &obs);
            let b = run(&mut plain, &obs);
            let (sa, sb) = (packed.stages().unwrap(), plain.stages().unwrap());
            assert_eq!(sa.vision, sb.vision, "{name}: vision features differ");
            assert_eq!(
                sa.prefill_hidden, sb.prefill_hidden,
                "{name}: prefill differs"
            );
            assert_eq!(sa.action_ids, sb.action_ids, "{name}: tokens differ");
            assert_eq!(a, b, "{name}: chunk differs");
        }
    }
}

#[test]
fn long_instructions_are_truncated_to_the_text_slots() {
    let d = temp_dir("policy-truncate");
    let path = tiny_vla(&d, "f32", &[]);
    let file = ModelFile::open(&path).unwrap();
    let mut p = Policy::load(&file, options(false)).unwrap();
    let slots = p.layout().text_len;
    let long = observation(5, slots + 7);
    let mut cut = long.clone();
    cut.2.truncate(slots);
    let mut chunk = vec![0.0; p.chunk_len()];
    let rep = p
        .step(
            &Observation {
                frame: &long.0,
                qpos: &long.1,
                text: &long.2,
            },
            &mut chunk,
        )
        .unwrap();
    assert!(rep.text_truncated);
    assert_eq!(chunk, run(&mut p, &cut));
}

/// A tokenizer trained on 32-step chunks (8 latent steps at the tiny tokenizer's two
/// halvings) makes an answer of 128 action tokens: the policy loads, steps twice to the
/// same finite chunk of 32 × 14 targets (the timing table once stopped at 64 passes).
#[test]
fn a_long_answer_loads_and_steps() {
    let d = temp_dir("policy-long");
    let path = tiny_vla_chunk(&d, "f32", &[], 32);
    let file = ModelFile::open(&path).unwrap();
    let mut p = Policy::load(&file, options(false)).expect("a 128-token answer loads");
    assert_eq!(p.chunk_len(), 32 * 14);
    let obs = observation(3, 5);
    let a = run(&mut p, &obs);
    assert!(a.iter().all(|v| v.is_finite()));
    assert_eq!(a, run(&mut p, &obs));
}

/// A model file marked for parallel decoding decides its whole answer in one LM pass
/// after the prefill, for every weight type: the ids stay in their heads, the step is
/// deterministic and equal on 1 and 2 threads, a drafter changes nothing (there is no
/// draft to verify), and the logits are not the autoregressive decoding's of the same
/// weights. A 32-step chunk's answer block (159 positions) is longer than the tiny
/// prompt: the LM rows are sized for it. (Token agreement with the PyTorch reference is
/// `vla.test_train`'s.)
#[test]
fn a_parallel_model_decodes_its_answer_in_one_pass() {
    let d = temp_dir("policy-parallel");
    for (name, types, chunk_len) in [
        ("f32", vec![], 8),
        ("q8", vec!["lm=q8_0", "embed=q8_0"], 8),
        ("q4", vec!["lm=q4_0", "embed=q8_0"], 8),
        ("f32-long", vec![], 32),
    ] {
        let par = tiny_vla_with(
            &d,
            &format!("par-{name}"),
            &types,
            chunk_len,
            DecodeMode::Parallel,
        );
        let ar = tiny_vla_with(
            &d,
            &format!("ar-{name}"),
            &types,
            chunk_len,
            DecodeMode::Autoregressive,
        );
        let (fp, fa) = (
            ModelFile::open(&par).unwrap(),
            ModelFile::open(&ar).unwrap(),
        );
        let mut p = Policy::load(&fp, options(false)).expect("a parallel model loads");
        let mut one = Policy::load(
            &fp,
            PolicyOptions {
                threads: 1,
                drafter: Drafter::PreviousAnswer,
                ..options(false)
            },
        )
        .unwrap();
        let mut a = Policy::load(&fa, options(false)).unwrap();
        for seed in 0..3 {
            let obs = observation(40 + seed, 6);
            let (chunk, rep) = {
                let mut c = vec![0.0; p.chunk_len()];
                let o = Observation {
                    frame: &obs.0,
                    qpos: &obs.1,
                    text: &obs.2,
                };
                let rep = p.step(&o, &mut c).unwrap();
                (c, rep)
            };
            assert_eq!(rep.times.decode_passes, 1, "{name}: decode passes");
            assert!(chunk.iter().all(|v| v.is_finite()), "{name}");
            let st = p.stages().unwrap();
            let (ids, logits) = (st.action_ids.to_vec(), st.step_logits.to_vec());
            let codes = logits.len() / ids.len();
            // Two arms × chunk_len / 4 latent steps (the tiny tokenizer halves twice).
            let heads = ids.len() / (2 * chunk_len / 4);
            for (s, &id) in ids.iter().enumerate() {
                assert_eq!(
                    id as usize / codes,
                    s % heads,
                    "{name}: slot {s} outside its head"
                );
            }
            // Twice (the second step may reuse the text prefix's cache) and on one thread
            // with a drafter: the same chunk bit for bit.
            assert_eq!(run(&mut p, &obs), chunk, "{name}: not deterministic");
            assert_eq!(
                run(&mut one, &obs),
                chunk,
                "{name}: 1 thread + drafter differ"
            );
            assert_eq!(one.stages().unwrap().action_ids, &ids[..]);
            run(&mut a, &obs);
            let ar_logits = a.stages().unwrap().step_logits;
            let diff = ar_logits
                .iter()
                .zip(&logits)
                .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                diff > 1e-3,
                "{name}: parallel logits equal autoregressive ones"
            );
        }
    }
}

#[test]
fn bad_input_is_refused_and_the_policy_stays_usable() {
    let d = temp_dir("policy-bad");
    let path = tiny_vla(&d, "f32", &[]);
    let file = ModelFile::open(&path).unwrap();
    let mut p = Policy::load(&file, options(true)).unwrap();
    let good = observation(6, 5);
    let want = run(&mut p, &good);
    let mut chunk = vec![0.0; p.chunk_len()];
    let mut try_step = |frame: &[u8], qpos: &[f32], text: &[u32], out: &mut [f32]| {
        p.step(&Observation { frame, qpos, text }, out).map(|_| ())
    };
    let mut nan = good.1.clone();
    nan[3] = f32::NAN;
    assert!(matches!(
        try_step(&good.0, &nan, &good.2, &mut chunk),
        Err(RuntimeError::NonFinite { index: 3, .. })
    ));
    let mut inf = good.1.clone();
    inf[0] = f32::INFINITY;
    assert!(try_step(&good.0, &inf, &good.2, &mut chunk).is_err());
    let mut far = good.1.clone();
    far[13] = 40.0;
    assert!(matches!(
        try_step(&good.0, &far, &good.2, &mut chunk),
        Err(RuntimeError::OutOfRange { index: 13, .. })
    ));
    assert!(matches!(
        try_step(&good.0, &good.1[..13], &good.2, &mut chunk),
        Err(RuntimeError::WrongSize { .. })
    ));
    assert!(matches!(
        try_step(&good.0[..good.0.len() - 3], &good.1, &good.2, &mut chunk),
        Err(RuntimeError::WrongSize { .. })
    ));
    assert!(matches!(
        try_step(&good.0, &good.1, &[5, 1_000_000], &mut chunk),
        Err(RuntimeError::BadToken { index: 1, .. })
    ));
    let mut short = vec![0.0; 10];
    assert!(try_step(&good.0, &good.1, &good.2, &mut short).is_err());
    // Still usable, and unchanged by the refused calls.
    assert_eq!(run(&mut p, &good), want);
}

#[test]
fn an_action_tokenizer_file_is_not_a_policy() {
    let d = temp_dir("policy-kind");
    let src = d.join("m2tok.safetensors");
    m2tok_weights::fixtures::write_m2tok(&src, &m2tok_weights::fixtures::tiny_m2tok_config(), 3)
        .unwrap();
    let mut o = m2tok_weights::convert::ConvertOptions::new(src, d.join("tok.gguf"));
    o.types = m2tok_weights::convert::TypeChoice::all(m2tok_kernels::DType::F32);
    m2tok_weights::convert::convert(&o).unwrap();
    let file = ModelFile::open(d.join("tok.gguf")).unwrap();
    assert!(matches!(
        Policy::load(&file, options(true)),
        Err(RuntimeError::WrongModel(_))
    ));
}
