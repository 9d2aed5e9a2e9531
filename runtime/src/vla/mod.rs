//! The whole VLA policy step on the CPU (SPEC §2): frame preprocessing, SigLIP, image
//! projector, prompt, Qwen2 prefill over a preallocated KV cache, greedy decoding of the
//! action tokens with forced specials and head-restricted logits, the conversion module,
//! the M²Tok decoder and the anchor.
//!
//! [`Policy`] owns one arena sized at load; [`Policy::step`] allocates nothing.
//! `tools/vla/reference.py` is the PyTorch definition each stage is compared with.

mod bench;
pub mod buffers;
mod decode;
mod front;
mod options;
pub mod preprocess;
pub mod projector;
pub mod prompt;
pub mod qwen2;
pub mod siglip;

use crate::arena::Arena;
use crate::blocks::pack_for_amx;
pub use crate::compute::{Compute, ComputeNeeds};
use crate::error::{Result, RuntimeError};
use crate::m2tok::{ARMS, M2Tok, Workspace};
use buffers::{PolicyDims, PolicyHandles};
pub use decode::SpecCounts;
use m2tok_kernels::fpenv::FlushDenormals;
use m2tok_kernels::rope;
use m2tok_weights::{AnchorMode, DecodeMode, ModelConfig, ModelFile, ModelKind, VlaConfig};
pub use options::{Drafter, MAX_PASSES, Observation, PolicyOptions, StageTimes, StepReport};
use preprocess::Preprocess;
use projector::Projector;
use prompt::PromptLayout;
use qwen2::Qwen2;
use siglip::Siglip;
use std::time::Instant;

/// The VLA policy: weights borrowed from a model file, every working buffer in one arena.
pub struct Policy<'a> {
    vla: VlaConfig,
    vision: Siglip<'a>,
    image_proj: Projector<'a>,
    lm: Qwen2<'a>,
    m2tok: M2Tok<'a>,
    m2ws: Workspace,
    pre: Preprocess,
    layout: PromptLayout,
    compute: Compute,
    arena: Arena,
    h: PolicyHandles,
    visible: Vec<bool>,
    positions: usize,
    heads: usize,
    codes: usize,
    groups: usize,
    text_len_cached: Option<usize>,
    packed_bytes: usize,
    opts: PolicyOptions,
    /// The decode `ids` hold the last step's whole answer (a [`Drafter::PreviousAnswer`] draft).
    have_answer: bool,
    spec: decode::SpecState,
    /// The last step's chunk (absolute targets, `chunk_len × 14`), for motion drafts.
    prev_chunk: Vec<f32>,
    /// Per-arm deltas of a motion draft (`2 × chunk_len × action_dim`), encoded in place.
    motion: Vec<f32>,
    /// Actions of the last chunk executed when the next observation was captured.
    executed: usize,
}

fn wrong(msg: String) -> RuntimeError {
    RuntimeError::WrongModel(msg)
}

impl<'a> Policy<'a> {
    /// Loads every part from a VLA model file, checks the configs against the tensors,
    /// and allocates the arena (activations, KV cache, scratch) once.
    pub fn load(file: &'a ModelFile, opts: PolicyOptions) -> Result<Self> {
        let cfg = ModelConfig::read(file.header())?;
        if cfg.kind != ModelKind::Vla {
            return Err(wrong(
                "this file holds an action tokenizer only, not a VLA".into(),
            ));
        }
        cfg.check_tensors(file)?;
        let (Some(lm_cfg), Some(vis_cfg), Some(proj_cfg), Some(vla)) = (
            cfg.lm.clone(),
            cfg.vision.clone(),
            cfg.projector.clone(),
            cfg.vla.clone(),
        ) else {
            return Err(wrong(
                "VLA file without its LM, vision or projector config".into(),
            ));
        };
        let m2 = &cfg.m2tok;
        if vis_cfg.channels != 3 {
            return Err(wrong(format!(
                "{} image channels; frames are RGB",
                vis_cfg.channels
            )));
        }
        if ARMS * prompt::STATE_PER_ARM != ARMS * m2.action_dim {
            return Err(wrong(format!(
                "action_dim {} is not 6 joints + gripper",
                m2.action_dim
            )));
        }
        let isa = opts.isa;
        let mut vision = Siglip::load(file, vis_cfg.clone())?;
        let mut image_proj = projector::load(file, "image_projector", &proj_cfg.image_dims)?;
        let action_proj = projector::load(file, "action_projector", &proj_cfg.action_dims)?;
        let mut lm = Qwen2::load(file, lm_cfg.clone())?;
        let m2tok = M2Tok::load(file, isa)?;
        let m2ws = m2tok.workspace()?;
        let pre = Preprocess::new(
            opts.frame_width,
            opts.frame_height,
            vis_cfg.image_size,
            vis_cfg.patch,
            &vis_cfg.image_mean,
            &vis_cfg.image_std,
        )?;
        let (heads, codes, r) = (m2.quant_heads, m2.codes, m2.latent_steps());
        let groups = ARMS * r;
        let layout = PromptLayout::new(vla.text_len, vis_cfg.tokens());
        // The prefill, then per group: heads single-token passes, the last of which is
        // replaced by a three-token pass (code, <eoa>, next <soa>) except in the last group.
        let positions = layout.prefill_len() + (groups * (heads + 2)).max(opts.extra_positions);
        if positions > lm_cfg.max_positions {
            return Err(wrong(format!(
                "a step needs {positions} positions, the LM has {}",
                lm_cfg.max_positions
            )));
        }
        let passes = groups * heads;
        if passes > MAX_PASSES {
            return Err(wrong(format!("{passes} decode passes exceed {MAX_PASSES}")));
        }

        let (t_img, hv, vi) = (vis_cfg.tokens(), vis_cfg.hidden, vis_cfg.intermediate);
        let (h, qw, kvw, iw) = (
            lm_cfg.hidden,
            lm_cfg.heads * lm_cfg.head_dim,
            lm_cfg.kv_heads * lm_cfg.head_dim,
            lm_cfg.intermediate,
        );
        // LM rows one pass runs: the prefill's, or a parallel answer block's if longer.
        let n = layout.prefill_len().max(match vla.decode {
            DecodeMode::Parallel => decode::parallel_block_len(groups, heads),
            DecodeMode::Autoregressive => 0,
        });
        let (pr, per) = pre.patches_shape();
        let pw = image_proj.widest().max(action_proj.widest());
        let dims = PolicyDims {
            resize_temp: pre.temp_len(),
            resized: pre.resized_len(),
            patches: pr * per,
            image_tokens: t_img,
            vision_hidden: hv,
            vision_intermediate: vi,
            vision_attention: vision.attn_scratch_len(opts.threads.max(1)),
            projector_widest: pw,
            action_ids: heads * codes,
            hidden: h,
            q_width: qw,
            kv_width: kvw,
            intermediate: iw,
            layers: lm_cfg.layers,
            head_dim: lm_cfg.head_dim,
            prefill: n,
            positions,
            lm_attention: lm.attn_scratch_len(n, positions, opts.threads.max(1)),
            passes,
            codes,
            text_len: vla.text_len,
            chunk_values: m2.chunk_len * ARMS * m2.action_dim,
        };
        let (arena_layout, hs) = PolicyHandles::layout(&dims);
        let mut arena = Arena::new(arena_layout)?;
        {
            let lm_bufs = hs.lm.borrow(&mut arena)?;
            rope::rope_tables(
                lm_cfg.rope_theta,
                lm_cfg.head_dim,
                lm_bufs.rope_cos,
                lm_bufs.rope_sin,
            )?;
        }
        let mut compute = Compute::new(isa, opts.threads)?;
        let needs = ComputeNeeds {
            rows: n.max(t_img).max(heads * codes),
            depth: [per, hv, vi, h, qw, iw, pw].into_iter().max().unwrap_or(0),
            attention_amx: vision.attn_amx_len().max(lm.attn_amx_len(n, positions)),
        };
        let amx_on = opts.amx && compute.enable_amx(&needs);
        if opts.bf16_dot {
            compute.enable_bf16_dot(&needs);
        }
        if opts.int8_activations {
            compute.enable_int8(&needs, opts.int8_many_rows);
        }
        let packed_bytes = if amx_on && opts.pack_amx_weights {
            pack_for_amx(&mut compute, &mut vision)?
                + pack_for_amx(&mut compute, &mut image_proj)?
                + pack_for_amx(&mut compute, &mut lm)?
        } else {
            0
        };
        // The conversion module's output for every (head, code) is a constant of the
        // weights: compute the table once instead of three products per action token.
        {
            let cb = m2tok.normalized_codebooks();
            let t = hs.actions.borrow(&mut arena)?;
            action_proj.forward(&mut compute, cb, heads * codes, [t.a, t.b], t.table)?;
        }
        let visible = vec![true; positions];
        Ok(Policy {
            vla,
            vision,
            image_proj,
            lm,
            m2tok,
            m2ws,
            pre,
            layout,
            compute,
            arena,
            h: hs,
            visible,
            positions,
            heads,
            codes,
            groups,
            text_len_cached: None,
            packed_bytes,
            opts,
            have_answer: false,
            spec: decode::SpecState::default(),
            prev_chunk: vec![0.0; m2.chunk_len * ARMS * m2.action_dim],
            motion: vec![0.0; m2.chunk_len * ARMS * m2.action_dim],
            executed: m2.chunk_len,
        })
    }

    /// How many actions of the last chunk the robot had executed when the next
    /// observation was captured (a motion draft continues from there; the default, a
    /// whole chunk, is what synchronous execution does). Clamped to the chunk length.
    pub fn set_executed(&mut self, actions: usize) {
        self.executed = actions.min(self.m2tok.config().chunk_len);
    }

    /// A motion draft for `qpos` into the decode `draft`: the last chunk from action
    /// `executed` on, continued by holding or at constant velocity, as deltas to `qpos`
    /// (the anchor), encoded per arm.
    fn motion_draft(&mut self, qpos: &[f32], velocity: bool) -> Result<()> {
        let c = self.m2tok.config();
        let (t, a) = (c.chunk_len, c.action_dim);
        let per = ARMS * a;
        let s = self.vla.action_scale;
        for step in 0..t {
            let src = step + self.executed;
            for (j, &q) in qpos.iter().enumerate().take(per) {
                let at = |i: usize| self.prev_chunk[i * per + j];
                let v = if src < t {
                    at(src)
                } else if velocity && t >= 2 {
                    at(t - 1) + (src - (t - 1)) as f32 * (at(t - 1) - at(t - 2))
                } else {
                    at(t - 1)
                };
                let anchor = match self.vla.anchor {
                    AnchorMode::QposNow => q,
                    AnchorMode::None => 0.0,
                };
                let (arm, k) = (j / a, j % a);
                self.motion[(arm * t + step) * a + k] = (v - anchor) / s;
            }
        }
        let d = self.h.decode.borrow(&mut self.arena)?;
        self.m2tok
            .encode_batch(&mut self.m2ws, &self.motion, d.draft)
    }

    /// The prompt layout (positions of each part).
    pub fn layout(&self) -> &PromptLayout {
        &self.layout
    }

    /// The VLA conventions read from the file.
    pub fn vla_config(&self) -> &VlaConfig {
        &self.vla
    }

    /// Values per output chunk (`chunk_len × 14`).
    pub fn chunk_len(&self) -> usize {
        let c = self.m2tok.config();
        c.chunk_len * ARMS * c.action_dim
    }

    /// The language model (for byte counts and configs).
    pub fn lm(&self) -> &Qwen2<'a> {
        &self.lm
    }

    /// Threads the products use.
    pub fn threads(&self) -> usize {
        self.compute.threads()
    }

    /// Whether prefill-sized products go through AMX.
    pub fn uses_amx(&self) -> bool {
        self.compute.amx_on()
    }

    /// Whether products of BF16 weights run on AVX-512 BF16 ([`PolicyOptions::bf16_dot`]).
    pub fn uses_bf16_dot(&self) -> bool {
        self.compute.bf16_dot_on()
    }

    /// Bytes of weights laid out as AMX tiles at load ([`PolicyOptions::pack_amx_weights`]).
    pub fn packed_weight_bytes(&self) -> usize {
        self.packed_bytes
    }

    /// Whether decode-sized quantized products run on int8 activations.
    pub fn uses_int8(&self) -> bool {
        self.compute.int8_on()
    }

    /// Whether many-row quantized products (prefill, vision) run on int8 activations.
    pub fn uses_int8_many_rows(&self) -> bool {
        self.compute.int8_many_rows_on()
    }

    /// Checks an observation without running the model: joint count, finite joints within
    /// `joint_abs_max`, frame and instruction sizes. [`Policy::step`] runs it first; a daemon
    /// runs it alone to tell the client's bad input from a fault of the model.
    pub fn check(&self, obs: &Observation<'_>) -> Result<()> {
        let want = ARMS * self.m2tok.config().action_dim;
        if obs.qpos.len() != want {
            return Err(RuntimeError::WrongSize {
                what: "joint positions",
                got: obs.qpos.len(),
                expected: want,
            });
        }
        if let Some(index) = obs.qpos.iter().position(|v| !v.is_finite()) {
            return Err(RuntimeError::NonFinite {
                what: "joint positions",
                index,
            });
        }
        if let Some(i) = obs
            .qpos
            .iter()
            .position(|v| v.abs() > self.opts.joint_abs_max)
        {
            return Err(RuntimeError::OutOfRange {
                what: "joint positions",
                index: i,
                value: obs.qpos[i],
                limit: self.opts.joint_abs_max,
            });
        }
        if obs.frame.len() != self.pre.frame_len() {
            return Err(RuntimeError::WrongSize {
                what: "camera frame bytes (height × width × 3)",
                got: obs.frame.len(),
                expected: self.pre.frame_len(),
            });
        }
        let base = self.vla.tokens.base_len;
        if let Some(i) = obs.text.iter().position(|&t| t >= base) {
            return Err(RuntimeError::BadToken {
                index: i,
                id: obs.text[i],
                head: 0,
                lo: 0,
                hi: base,
            });
        }
        Ok(())
    }

    /// One policy step: writes the `chunk_len × 14` absolute joint targets into `chunk`.
    /// Bad input is refused before any state changes; the policy stays usable. With
    /// [`PolicyOptions::drafter`] set, the answer is decoded speculatively from that draft
    /// (same ids and chunk, bit for bit, in fewer LM passes when the draft is good).
    pub fn step(&mut self, obs: &Observation<'_>, chunk: &mut [f32]) -> Result<StepReport> {
        // A parallel-decoding model decides every slot in one pass: nothing to draft.
        let drafting = self.opts.drafter != Drafter::Off
            && self.vla.decode == DecodeMode::Autoregressive
            && self.have_answer
            && (!self.opts.draft_fallback || self.spec.try_drafts());
        let draft = if !drafting {
            1
        } else {
            match self.opts.drafter {
                Drafter::PreviousAnswer | Drafter::Jacobi => {
                    let d = self.h.decode.borrow(&mut self.arena)?;
                    d.draft.copy_from_slice(d.ids);
                }
                Drafter::MotionHold | Drafter::MotionVelocity => {
                    self.check(obs)?;
                    self.motion_draft(obs.qpos, self.opts.drafter == Drafter::MotionVelocity)?;
                }
                Drafter::Off => {}
            }
            self.opts.max_draft
        };
        let refine = drafting && self.opts.drafter == Drafter::Jacobi;
        self.run_step(obs, chunk, draft, refine)
    }

    /// [`Policy::step`] verifying the caller's `draft` of the answer (one id per action
    /// slot, `head · codes + code`, left arm first, as [`Stages::action_ids`]; an id
    /// outside its slot's head ends the draft there), up to `max_draft` slots per pass.
    /// Whatever the draft, the ids and chunk equal plain greedy decoding's bit for bit.
    pub fn step_with_draft(
        &mut self,
        obs: &Observation<'_>,
        chunk: &mut [f32],
        draft: &[u32],
        max_draft: usize,
    ) -> Result<StepReport> {
        let d = self.h.decode.borrow(&mut self.arena)?;
        if draft.len() != d.draft.len() {
            return Err(RuntimeError::WrongSize {
                what: "draft ids",
                got: draft.len(),
                expected: d.draft.len(),
            });
        }
        d.draft.copy_from_slice(draft);
        self.run_step(obs, chunk, max_draft.max(1), false)
    }

    fn run_step(
        &mut self,
        obs: &Observation<'_>,
        chunk: &mut [f32],
        max_draft: usize,
        refine: bool,
    ) -> Result<StepReport> {
        let t_start = Instant::now();
        self.check(obs)?;
        if chunk.len() != self.chunk_len() {
            return Err(RuntimeError::WrongSize {
                what: "action chunk",
                got: chunk.len(),
                expected: self.chunk_len(),
            });
        }
        let _flush = self.opts.flush_denormals.then(FlushDenormals::enable);
        let mut rep = StepReport::default();
        self.have_answer = false;
        self.front(obs, &mut rep)?;
        rep.spec = match self.vla.decode {
            DecodeMode::Autoregressive => self.decode_answer(&mut rep, max_draft, refine)?,
            DecodeMode::Parallel => self.decode_parallel(&mut rep)?,
        };
        let slots = self.groups * self.heads;
        if rep.spec.plain {
            self.spec.record_plain(slots, rep.times.decode_total_us);
        } else {
            self.spec
                .record(slots, rep.times.decode_passes, rep.times.decode_total_us);
        }

        // M²Tok decoder for both arms, then the anchor.
        let t = Instant::now();
        {
            let cb = self.h.chunk.borrow(&mut self.arena)?;
            self.m2tok.decode_chunk(&mut self.m2ws, cb.ids, cb.deltas)?;
            let per = ARMS * self.m2tok.config().action_dim;
            let s = self.vla.action_scale;
            for (row_out, row_d) in chunk.chunks_exact_mut(per).zip(cb.deltas.chunks_exact(per)) {
                for j in 0..per {
                    let anchor = match self.vla.anchor {
                        AnchorMode::QposNow => obs.qpos[j],
                        AnchorMode::None => 0.0,
                    };
                    row_out[j] = anchor + s * row_d[j];
                }
            }
        }
        if chunk.len() == self.prev_chunk.len() {
            self.prev_chunk.copy_from_slice(chunk);
        }
        // Only a whole step leaves an answer and a chunk a later draft may start from.
        self.have_answer = true;
        rep.times.m2tok_us = us(t);
        rep.times.total_us = us(t_start);
        Ok(rep)
    }

    /// Stage outputs of the last step, for comparison with the reference: vision
    /// features `[tokens, hidden_v]`, image embeddings `[tokens, hidden]`, the final-norm
    /// hidden state at the prefill's last position, every decode pass's head logits
    /// `[passes, codes]`, the action ids (`head · codes + code`, left arm first) and the
    /// in-chunk deltas `[chunk_len, 14]`.
    pub fn stages(&self) -> Result<Stages<'_>> {
        let h = &self.h;
        Ok(Stages {
            vision: self.arena.get(h.vision.x)?,
            image_embeddings: self.arena.get(h.image.embeddings)?,
            prefill_hidden: self.arena.get(h.prefill_hidden)?,
            step_logits: self.arena.get(h.decode.logits)?,
            action_ids: self.arena.get(h.decode.ids)?,
            deltas: self.arena.get(h.chunk.deltas)?,
            resized: self.arena.get(h.frame.resized)?,
            prompt_ids: self.arena.get(h.prompt.ids)?,
        })
    }
}

/// Borrowed views of the last step's intermediate results.
pub struct Stages<'s> {
    /// Vision features.
    pub vision: &'s [f32],
    /// Projected image embeddings.
    pub image_embeddings: &'s [f32],
    /// Final-norm hidden state at the prefill's last position.
    pub prefill_hidden: &'s [f32],
    /// Head-restricted logits of every decode pass.
    pub step_logits: &'s [f32],
    /// Chosen action ids.
    pub action_ids: &'s [u32],
    /// Decoded in-chunk deltas.
    pub deltas: &'s [f32],
    /// The resized u8 frame.
    pub resized: &'s [u8],
    /// Prefill token ids.
    pub prompt_ids: &'s [u32],
}

/// Microseconds since `t`.
fn us(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e6
}
