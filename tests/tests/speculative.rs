//! Exact speculative decoding: whatever the draft — the model's own answer, all wrong,
//! wrong only at the last slot, ids outside their head, random, the previous step's
//! answer — the ids, every slot's logits and the chunk are bit-identical to plain greedy
//! decoding, for every weight type, int8 activations and AMX on and off, one and two
//! threads; and good drafts take fewer LM passes (so the drafts are really used).

use m2tok_runtime::vla::{Drafter, Observation, Policy, PolicyOptions, StepReport};
use m2tok_tests::temp_dir;
use m2tok_tests::vla::{FRAME, observation, tiny_vla};
use m2tok_weights::ModelFile;

/// Ids, logits and chunk of one step, as bits.
#[derive(PartialEq, Debug)]
struct Answer {
    ids: Vec<u32>,
    logits: Vec<u32>,
    chunk: Vec<u32>,
}

fn answer(p: &Policy<'_>, chunk: &[f32]) -> Answer {
    let s = p.stages().unwrap();
    Answer {
        ids: s.action_ids.to_vec(),
        logits: s.step_logits.iter().map(|v| v.to_bits()).collect(),
        chunk: chunk.iter().map(|v| v.to_bits()).collect(),
    }
}

fn obs_of(o: &(Vec<u8>, Vec<f32>, Vec<u32>)) -> Observation<'_> {
    Observation {
        frame: &o.0,
        qpos: &o.1,
        text: &o.2,
    }
}

/// Drafts of every kind for a step whose plain answer is `ids` (`codes` per head).
fn drafts(ids: &[u32], prev: &[u32], codes: u32, seed: u64) -> Vec<(&'static str, Vec<u32>)> {
    let head = |i: usize| ids[i] / codes;
    let wrong: Vec<u32> = ids
        .iter()
        .enumerate()
        .map(|(i, &id)| head(i) * codes + (id % codes + 1) % codes)
        .collect();
    let mut last_wrong = ids.to_vec();
    let n = ids.len();
    last_wrong[n - 1] = wrong[n - 1];
    let mut second_last_wrong = ids.to_vec();
    second_last_wrong[n - 2] = wrong[n - 2];
    let mut out_of_head = ids.to_vec();
    // Another head's id (a neighbour's), then one beyond every head.
    let m = n / 2;
    out_of_head[m] = if head(m) > 0 {
        ids[m] - codes
    } else {
        ids[m] + codes
    };
    out_of_head[n / 2 + 3] = u32::MAX;
    let mut s = seed | 1;
    let random: Vec<u32> = (0..n)
        .map(|i| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            head(i) * codes + (s % u64::from(codes)) as u32
        })
        .collect();
    // Right for a while, then wrong, then right again (a draft that re-joins).
    let mut rejoin = ids.to_vec();
    for v in rejoin.iter_mut().skip(n / 4).take(3) {
        *v = head(0) * codes + (*v % codes + 1) % codes;
    }
    vec![
        ("oracle", ids.to_vec()),
        ("all wrong", wrong),
        ("wrong at the last slot", last_wrong),
        ("wrong at the second last slot", second_last_wrong),
        ("out of head", out_of_head),
        ("random", random),
        ("re-joining", rejoin),
        ("previous answer", prev.to_vec()),
    ]
}

#[test]
fn speculative_decoding_is_bit_identical_to_plain_decoding() {
    use m2tok_kernels::cpu::require;
    let d = temp_dir("speculative");
    let mut steps = 0usize;
    for (name, types) in [
        ("f32", vec![]),
        ("bf16", vec!["all=bf16", "m2tok=f32"]),
        ("q8", vec!["vision=bf16", "lm=q8_0", "embed=q8_0"]),
        ("q4", vec!["vision=bf16", "lm=q4_0", "embed=q8_0"]),
        ("q8 all", vec!["all=q8_0", "m2tok=f32"]),
    ] {
        let path = tiny_vla(&d, name, &types);
        let file = ModelFile::open(&path).unwrap();
        // The last case runs BF16 products on AVX-512 BF16, whose verify passes are
        // not split into row groups.
        for (threads, amx, int8, bf16_dot) in [
            (1, false, false, false),
            (2, false, true, false),
            (2, true, true, false),
            (1, false, true, false),
            (2, false, true, true),
        ] {
            let opts = PolicyOptions {
                frame_width: FRAME.0,
                frame_height: FRAME.1,
                threads,
                amx,
                bf16_dot,
                int8_activations: int8,
                ..PolicyOptions::default()
            };
            let mut plain = Policy::load(&file, opts.clone()).unwrap();
            if amx && !require("amx", plain.uses_amx()) {
                continue;
            }
            if bf16_dot
                && !require(
                    "bf16",
                    m2tok_kernels::matmul::bf16dot::is_available(m2tok_kernels::Isa::detect()),
                )
            {
                continue;
            }
            assert_eq!(plain.uses_bf16_dot(), bf16_dot);
            let spec_opts = PolicyOptions {
                drafter: Drafter::PreviousAnswer,
                ..opts.clone()
            };
            let mut spec = Policy::load(&file, spec_opts).unwrap();
            // The built-in drafters through `step`: the previous answer, and the previous
            // chunk's motion (held, constant velocity) from a varying executed count.
            let mut built_in: Vec<(Drafter, Policy<'_>)> = [
                Drafter::PreviousAnswer,
                Drafter::MotionHold,
                Drafter::MotionVelocity,
                Drafter::Jacobi,
            ]
            .into_iter()
            .map(|drafter| {
                let o = PolicyOptions {
                    drafter,
                    ..opts.clone()
                };
                (drafter, Policy::load(&file, o).unwrap())
            })
            .collect();
            let mut chunk = vec![0.0; plain.chunk_len()];
            let mut prev_ids: Option<Vec<u32>> = None;
            for i in 0..8u64 {
                // Consecutive observations share the frame half the time, as a robot's do.
                let o = observation(200 + i / 2, 5 + (i % 3) as usize * 7);
                let rep: StepReport = plain.step(&obs_of(&o), &mut chunk).unwrap();
                let want = answer(&plain, &chunk);
                let slots = want.ids.len();
                let codes = plain.stages().unwrap().step_logits.len() / slots;
                let prev = prev_ids.clone().unwrap_or_else(|| want.ids.clone());
                for max_draft in [2, 7, slots] {
                    for (kind, draft) in drafts(&want.ids, &prev, codes as u32, i) {
                        let r = spec
                            .step_with_draft(&obs_of(&o), &mut chunk, &draft, max_draft)
                            .unwrap();
                        let got = answer(&spec, &chunk);
                        assert!(
                            got == want,
                            "{name}, {threads} threads, AMX {amx}, int8 {int8}, max draft {max_draft}, \
                             {kind} draft, observation {i}: the speculative step differs from plain decoding"
                        );
                        assert!(r.spec.accepted <= r.spec.drafted);
                        if kind == "oracle" {
                            assert_eq!(
                                r.spec.accepted, r.spec.drafted,
                                "{kind}: every token accepted"
                            );
                            assert!(
                                r.times.decode_passes < rep.times.decode_passes,
                                "{name}: an oracle draft took {} passes, plain {}",
                                r.times.decode_passes,
                                rep.times.decode_passes
                            );
                        }
                        steps += 1;
                    }
                }
                for (drafter, p) in &mut built_in {
                    p.set_executed(i as usize % 10);
                    let r = p.step(&obs_of(&o), &mut chunk).unwrap();
                    assert_eq!(
                        answer(p, &chunk),
                        want,
                        "{name}: {drafter:?} drafter differs"
                    );
                    assert!(
                        i == 0 || r.spec.plain || r.spec.drafted > 0,
                        "{drafter:?}: no draft used"
                    );
                    steps += 1;
                }
                prev_ids = Some(want.ids);
            }
        }
    }
    assert!(steps > 1000, "only {steps} speculative steps checked");
}

#[test]
fn a_draft_of_the_wrong_length_is_refused_and_the_policy_stays_usable() {
    let d = temp_dir("speculative-bad");
    let path = tiny_vla(&d, "f32", &[]);
    let file = ModelFile::open(&path).unwrap();
    let opts = PolicyOptions {
        frame_width: FRAME.0,
        frame_height: FRAME.1,
        ..PolicyOptions::default()
    };
    let mut p = Policy::load(&file, opts).unwrap();
    let o = observation(3, 4);
    let mut chunk = vec![0.0; p.chunk_len()];
    p.step(&obs_of(&o), &mut chunk).unwrap();
    let want = answer(&p, &chunk);
    let n = want.ids.len();
    assert!(
        p.step_with_draft(&obs_of(&o), &mut chunk, &vec![0; n + 1], 8)
            .is_err()
    );
    assert!(p.step_with_draft(&obs_of(&o), &mut chunk, &[], 8).is_err());
    p.step_with_draft(&obs_of(&o), &mut chunk, &want.ids, 8)
        .unwrap();
    assert_eq!(answer(&p, &chunk), want);
}

#[test]
fn without_the_fallback_every_step_after_the_first_is_drafted() {
    let d = temp_dir("speculative-fallback");
    let path = tiny_vla(&d, "f32", &[]);
    let file = ModelFile::open(&path).unwrap();
    let opts = PolicyOptions {
        frame_width: FRAME.0,
        frame_height: FRAME.1,
        drafter: Drafter::PreviousAnswer,
        ..PolicyOptions::default()
    };
    let mut plain = Policy::load(
        &file,
        PolicyOptions {
            drafter: Drafter::Off,
            ..opts.clone()
        },
    )
    .unwrap();
    let mut chunk = vec![0.0; plain.chunk_len()];
    for fallback in [true, false] {
        let o2 = PolicyOptions {
            draft_fallback: fallback,
            ..opts.clone()
        };
        let mut p = Policy::load(&file, o2).unwrap();
        let mut plain_steps = 0;
        // More steps than the periodic plain probe's period: with the fallback on, at
        // least that probe decodes plainly, whatever the drafts' acceptance.
        for i in 0..40u64 {
            let o = observation(300 + i, 6 + (i % 4) as usize);
            plain.step(&obs_of(&o), &mut chunk).unwrap();
            let want = answer(&plain, &chunk);
            let r = p.step(&obs_of(&o), &mut chunk).unwrap();
            assert_eq!(answer(&p, &chunk), want, "step {i}, fallback {fallback}");
            if i > 0 {
                plain_steps += usize::from(r.spec.plain);
                if !fallback {
                    assert!(r.spec.drafted > 0, "step {i} verified no draft");
                }
            }
        }
        if fallback {
            assert!(plain_steps > 0, "the fallback never decoded plainly");
        } else {
            assert_eq!(
                plain_steps, 0,
                "without the fallback, a step decoded plainly"
            );
        }
    }
}
