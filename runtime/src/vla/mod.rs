//! The whole VLA policy step on the CPU (SPEC §2): frame preprocessing, SigLIP, image
//! projector, prompt, Qwen2 prefill over a preallocated KV cache, greedy decoding of the
//! action tokens with forced specials and head-restricted logits, the conversion module,
//! the M²Tok decoder and the anchor.
//!
//! [`Policy`] owns one arena sized at load; [`Policy::step`] allocates nothing.
//! `tools/vla/reference.py` is the PyTorch definition each stage is compared with.

pub mod preprocess;
pub mod projector;
pub mod prompt;
pub mod qwen2;
pub mod siglip;

use crate::arena::{Arena, ArenaLayout, Buf};
use crate::blocks::pack_for_amx;
pub use crate::compute::{Compute, ComputeNeeds};
use crate::error::{Result, RuntimeError};
use crate::m2tok::{ARMS, M2Tok, Workspace};
use m2tok_kernels::fpenv::FlushDenormals;
use m2tok_kernels::{Isa, rope};
use m2tok_weights::{AnchorMode, ModelConfig, ModelFile, ModelKind, VlaConfig};
use preprocess::Preprocess;
use projector::Projector;
use prompt::PromptLayout;
use qwen2::{KvCache, LmBuffers, Qwen2};
use siglip::{Siglip, VisionBuffers};
use std::time::Instant;

/// Most LM passes one step can make (prefill, then one per generated token or forced
/// group); sizes the timing table.
pub const MAX_PASSES: usize = 64;

/// Load-time choices of a policy.
#[derive(Clone, Debug)]
pub struct PolicyOptions {
    /// Camera frame width in pixels.
    pub frame_width: usize,
    /// Camera frame height in pixels.
    pub frame_height: usize,
    /// Threads for the products (the caller's included).
    pub threads: usize,
    /// Route products of 32+ rows (prefill, vision) through AMX BF16 when the CPU has it.
    /// Faster, but rounds those products' inputs to bfloat16: results differ slightly
    /// from the F32 path.
    pub amx: bool,
    /// Quantize the activations of decode-sized products (≤ 4 rows) with Q8_0/Q4_0 weights
    /// to int8 per 32-value block and use AVX-512 VNNI integer dot products (ignored
    /// without VNNI; no effect on F32/F16/BF16 weights). On by default, as in llama.cpp's
    /// quantized products: 1.5–2× faster decode; results differ from the F32-activation
    /// path by the activations' 8-bit rounding, at the same token agreement with the
    /// reference (reported by `tools/vla/compare_rust.py`).
    pub int8_activations: bool,
    /// With AMX on, lay the vision, image-projector and LM product weights out once at
    /// load as AMX tiles (bfloat16, ~2 bytes per weight: ~1.5 GB at full size), so
    /// prefill-sized products stop expanding them on every call. Same outputs bit for
    /// bit; costs the memory and about a second of load time.
    pub pack_amx_weights: bool,
    /// Flush denormal floats to zero during a step (FTZ/DAZ, as inference runtimes do):
    /// masked attention weights otherwise underflow into denormals, each a ~100-cycle
    /// microcode assist (it doubled the prefill attention here). Changes only values
    /// below 1.2e-38.
    pub flush_denormals: bool,
    /// Keep the keys/values of `<s> <sot> text <eot>` while the instruction is unchanged
    /// (exact: those positions see nothing that changes).
    pub reuse_text_prefix: bool,
    /// KV-cache positions beyond the M²Tok answer's, for [`Policy::bench_answer`] runs
    /// with longer answers (0 in production).
    pub extra_positions: usize,
    /// Largest |joint value| accepted, radians; larger values are refused as bad input.
    pub joint_abs_max: f32,
    /// Kernel instruction set.
    pub isa: Isa,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            frame_width: 640,
            frame_height: 480,
            threads: 2,
            amx: false,
            int8_activations: true,
            pack_amx_weights: true,
            flush_denormals: true,
            reuse_text_prefix: true,
            extra_positions: 0,
            joint_abs_max: 2.0 * std::f32::consts::PI,
            isa: Isa::detect(),
        }
    }
}

/// One observation: an RGB frame (u8, `height × width × 3`), the 14 joint positions
/// (left arm's 7, then right arm's, radians; grippers in their own units) and the
/// instruction's token ids (already tokenized; at most `text_len` are used).
#[derive(Clone, Copy, Debug)]
pub struct Observation<'o> {
    /// Camera frame bytes.
    pub frame: &'o [u8],
    /// Joint positions.
    pub qpos: &'o [f32],
    /// Instruction token ids.
    pub text: &'o [u32],
}

/// Time of each stage of the last step, microseconds.
#[derive(Clone, Copy, Debug)]
pub struct StageTimes {
    /// Resize and normalisation.
    pub preprocess_us: f64,
    /// Vision tower.
    pub vision_us: f64,
    /// Image projector.
    pub projector_us: f64,
    /// Prompt embedding and prefill.
    pub prefill_us: f64,
    /// Each decode pass after the prefill (`decode_passes` of them).
    pub decode_us: [f64; MAX_PASSES],
    /// Decode passes recorded in `decode_us` (at most [`MAX_PASSES`]).
    pub decode_passes: usize,
    /// All decode passes together.
    pub decode_total_us: f64,
    /// M²Tok decoder and anchor.
    pub m2tok_us: f64,
    /// Whole step.
    pub total_us: f64,
}

impl Default for StageTimes {
    fn default() -> Self {
        StageTimes {
            preprocess_us: 0.0,
            vision_us: 0.0,
            projector_us: 0.0,
            prefill_us: 0.0,
            decode_us: [0.0; MAX_PASSES],
            decode_passes: 0,
            decode_total_us: 0.0,
            m2tok_us: 0.0,
            total_us: 0.0,
        }
    }
}

/// What a step reports besides the chunk.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepReport {
    /// Stage timings.
    pub times: StageTimes,
    /// The instruction had more than `text_len` ids and was cut.
    pub text_truncated: bool,
    /// The text prefix's keys/values were reused from the previous step.
    pub reused_text_prefix: bool,
    /// Positions the prefill ran.
    pub prefill_positions: usize,
}

#[derive(Clone, Copy)]
struct Bufs {
    temp: Buf<u8>,
    resized: Buf<u8>,
    patches: Buf<f32>,
    vx: Buf<f32>,
    vxn: Buf<f32>,
    vq: Buf<f32>,
    vk: Buf<f32>,
    vv: Buf<f32>,
    va: Buf<f32>,
    vh: Buf<f32>,
    vattn: Buf<f32>,
    pa: Buf<f32>,
    pb: Buf<f32>,
    img: Buf<f32>,
    lx: Buf<f32>,
    lxn: Buf<f32>,
    lq: Buf<f32>,
    la: Buf<f32>,
    lg: Buf<f32>,
    lu: Buf<f32>,
    lattn: Buf<f32>,
    kcache: Buf<f32>,
    vcache: Buf<f32>,
    cos: Buf<f32>,
    sin: Buf<f32>,
    hidden: Buf<f32>,
    prefill_hidden: Buf<f32>,
    logits: Buf<f32>,
    actions: Buf<f32>,
    ids: Buf<u32>,
    prompt: Buf<u32>,
    text: Buf<u32>,
    deltas: Buf<f32>,
}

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
    b: Bufs,
    visible: Vec<bool>,
    positions: usize,
    heads: usize,
    codes: usize,
    groups: usize,
    text_len_cached: Option<usize>,
    packed_bytes: usize,
    opts: PolicyOptions,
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
        let mut image_proj = Projector::load(file, "image_projector", &proj_cfg.image_dims)?;
        let action_proj = Projector::load(file, "action_projector", &proj_cfg.action_dims)?;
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
        let n = layout.prefill_len();
        let (pr, per) = pre.patches_shape();
        let pw = image_proj.widest().max(action_proj.widest());
        let mut l = ArenaLayout::new();
        let b = Bufs {
            temp: l.add::<u8>("resize_temp", pre.temp_len()),
            resized: l.add::<u8>("resized", pre.resized_len()),
            patches: l.add::<f32>("patches", pr * per),
            vx: l.add::<f32>("vision_x", t_img * hv),
            vxn: l.add::<f32>("vision_xn", t_img * hv),
            vq: l.add::<f32>("vision_q", t_img * hv),
            vk: l.add::<f32>("vision_k", t_img * hv),
            vv: l.add::<f32>("vision_v", t_img * hv),
            va: l.add::<f32>("vision_attn_out", t_img * hv),
            vh: l.add::<f32>("vision_mlp", t_img * vi),
            vattn: l.add::<f32>(
                "vision_attn_scratch",
                vision.attn_scratch_len(opts.threads.max(1)),
            ),
            pa: l.add::<f32>("proj_a", t_img.max(heads * codes) * pw),
            pb: l.add::<f32>("proj_b", t_img.max(heads * codes) * pw),
            img: l.add::<f32>("image_embeddings", t_img * h),
            lx: l.add::<f32>("lm_x", n * h),
            lxn: l.add::<f32>("lm_xn", n * h),
            lq: l.add::<f32>("lm_q", n * qw),
            la: l.add::<f32>("lm_attn_out", n * qw),
            lg: l.add::<f32>("lm_gate", n * iw),
            lu: l.add::<f32>("lm_up", n * iw),
            lattn: l.add::<f32>(
                "lm_attn_scratch",
                lm.attn_scratch_len(n, positions, opts.threads.max(1)),
            ),
            kcache: l.add::<f32>("k_cache", lm_cfg.layers * positions * kvw),
            vcache: l.add::<f32>("v_cache", lm_cfg.layers * positions * kvw),
            cos: l.add::<f32>("rope_cos", positions * lm_cfg.head_dim / 2),
            sin: l.add::<f32>("rope_sin", positions * lm_cfg.head_dim / 2),
            hidden: l.add::<f32>("hidden", h),
            prefill_hidden: l.add::<f32>("prefill_hidden", h),
            logits: l.add::<f32>("step_logits", passes * codes),
            actions: l.add::<f32>("action_embeddings", heads * codes * h),
            ids: l.add::<u32>("action_ids", passes),
            prompt: l.add::<u32>("prompt_ids", n),
            text: l.add::<u32>("cached_text", vla.text_len),
            deltas: l.add::<f32>("deltas", m2.chunk_len * ARMS * m2.action_dim),
        };
        let mut arena = Arena::new(l)?;
        {
            let [cos, sin] = arena.get_many_mut([b.cos, b.sin])?;
            rope::rope_tables(lm_cfg.rope_theta, lm_cfg.head_dim, cos, sin)?;
        }
        let mut compute = Compute::new(isa, opts.threads)?;
        let needs = ComputeNeeds {
            rows: n.max(t_img).max(heads * codes),
            depth: [per, hv, vi, h, qw, iw, pw].into_iter().max().unwrap_or(0),
            attention_amx: vision.attn_amx_len().max(lm.attn_amx_len(n, positions)),
        };
        let amx_on = opts.amx && compute.enable_amx(&needs);
        if opts.int8_activations {
            compute.enable_int8(&needs);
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
            let [pa, pb, actions] = arena.get_many_mut([b.pa, b.pb, b.actions])?;
            action_proj.forward(&mut compute, cb, heads * codes, pa, pb, actions)?;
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
            b,
            visible,
            positions,
            heads,
            codes,
            groups,
            text_len_cached: None,
            packed_bytes,
            opts,
        })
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

    /// Bytes of weights laid out as AMX tiles at load ([`PolicyOptions::pack_amx_weights`]).
    pub fn packed_weight_bytes(&self) -> usize {
        self.packed_bytes
    }

    /// Whether decode-sized quantized products run on int8 activations (VNNI).
    pub fn uses_int8(&self) -> bool {
        self.compute.int8_on()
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
    /// Bad input is refused before any state changes; the policy stays usable.
    pub fn step(&mut self, obs: &Observation<'_>, chunk: &mut [f32]) -> Result<StepReport> {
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
        self.front(obs, &mut rep)?;
        let b = self.b;
        let n = self.layout.prefill_len();
        let h = self.lm.cfg.hidden;

        // Decode: the answer's action tokens, specials forced.
        let tk = self.vla.tokens.clone();
        let (heads, codes, groups) = (self.heads, self.codes, self.groups);
        let r = groups / ARMS;
        let mut pos = n;
        let mut pass = 0;
        for g in 0..groups {
            for hd in 0..heads {
                let t = Instant::now();
                let slot = g * heads + hd;
                let first = tk.act_base as usize + hd * codes;
                let code = {
                    let [hidden, logits] = self.arena.get_many_mut([b.hidden, b.logits])?;
                    let row = &mut logits[slot * codes..(slot + 1) * codes];
                    self.lm.logits(&mut self.compute, hidden, first, row)?;
                    argmax(row).ok_or(RuntimeError::NonFinite {
                        what: "action logits",
                        index: slot,
                    })?
                };
                let id = (hd * codes + code) as u32;
                self.arena.get_mut(b.ids)?[slot] = id;
                if g == groups - 1 && hd == heads - 1 {
                    rep.times.decode_us[pass] = us(t);
                    pass += 1;
                    break;
                }
                let mut count = 1;
                {
                    let [x, actions] = self.arena.get_many_mut([b.lx, b.actions])?;
                    x[..h].copy_from_slice(&actions[id as usize * h..(id as usize + 1) * h]);
                    if hd == heads - 1 {
                        let arm = g / r;
                        let eoa = if arm == 0 { tk.left_eoa } else { tk.right_eoa };
                        let next_soa = if (g + 1) / r == 0 {
                            tk.left_soa
                        } else {
                            tk.right_soa
                        };
                        self.lm.embed_token(eoa, &mut x[h..2 * h])?;
                        self.lm.embed_token(next_soa, &mut x[2 * h..3 * h])?;
                        count = 3;
                    }
                }
                self.visible[pos..pos + count].fill(true);
                self.lm_pass(pos, count)?;
                pos += count;
                rep.times.decode_us[pass] = us(t);
                pass += 1;
            }
        }
        rep.times.decode_passes = pass;
        rep.times.decode_total_us = rep.times.decode_us[..pass].iter().sum();

        // M²Tok decoder for both arms, then the anchor.
        let t = Instant::now();
        {
            let (ids, deltas) = self.arena.get_ref_mut(b.ids, b.deltas)?;
            self.m2tok.decode_chunk(&mut self.m2ws, ids, deltas)?;
            let per = ARMS * self.m2tok.config().action_dim;
            let s = self.vla.action_scale;
            for (row_out, row_d) in chunk.chunks_exact_mut(per).zip(deltas.chunks_exact(per)) {
                for j in 0..per {
                    let anchor = match self.vla.anchor {
                        AnchorMode::QposNow => obs.qpos[j],
                        AnchorMode::None => 0.0,
                    };
                    row_out[j] = anchor + s * row_d[j];
                }
            }
        }
        rep.times.m2tok_us = us(t);
        rep.times.total_us = us(t_start);
        Ok(rep)
    }

    /// Preprocess, vision tower, image projector, prompt and prefill; leaves the final-norm
    /// hidden state of the prefill's last position in `hidden`.
    fn front(&mut self, obs: &Observation<'_>, rep: &mut StepReport) -> Result<()> {
        let b = self.b;
        // Preprocess.
        let t = Instant::now();
        {
            let [temp, resized] = self.arena.get_many_mut([b.temp, b.resized])?;
            self.pre.resize(obs.frame, temp, resized)?;
        }
        {
            let (resized, patches) = self.arena.get_ref_mut(b.resized, b.patches)?;
            self.pre.patches(resized, patches)?;
        }
        rep.times.preprocess_us = us(t);

        // Vision tower.
        let t = Instant::now();
        {
            let [patches, x, xn, q, k, v, a, hbuf, attn] = self.arena.get_many_mut([
                b.patches, b.vx, b.vxn, b.vq, b.vk, b.vv, b.va, b.vh, b.vattn,
            ])?;
            let mut vb = VisionBuffers {
                patches,
                x,
                xn,
                q,
                k,
                v,
                a,
                h: hbuf,
                attn,
            };
            self.vision.forward(&mut self.compute, &mut vb)?;
        }
        rep.times.vision_us = us(t);

        // Image projector.
        let t = Instant::now();
        {
            let t_img = self.vision.cfg.tokens();
            let [x, pa, pb, img] = self.arena.get_many_mut([b.vx, b.pa, b.pb, b.img])?;
            self.image_proj
                .forward(&mut self.compute, x, t_img, pa, pb, img)?;
        }
        rep.times.projector_us = us(t);

        // Prompt and prefill.
        let t = Instant::now();
        let layout = self.layout;
        let n = layout.prefill_len();
        let h = self.lm.cfg.hidden;
        let kept = obs.text.len().min(layout.text_len);
        let reuse = self.opts.reuse_text_prefix
            && self.text_len_cached == Some(kept)
            && self.arena.get(b.text)?[..kept] == obs.text[..kept];
        self.text_len_cached = None;
        {
            let [prompt_ids, cached] = self.arena.get_many_mut([b.prompt, b.text])?;
            rep.text_truncated = prompt::fill(
                &layout,
                &self.vla,
                obs.text,
                obs.qpos,
                prompt_ids,
                &mut self.visible,
            );
            cached[..kept].copy_from_slice(&obs.text[..kept]);
        }
        let start = if reuse { layout.text_prefix_len() } else { 0 };
        rep.reused_text_prefix = reuse;
        rep.prefill_positions = n - start;
        let image = layout.image_at..layout.image_at + layout.image_len;
        {
            let (prompt_ids, x) = self.arena.get_ref_mut(b.prompt, b.lx)?;
            for p in (start..n).filter(|p| !image.contains(p)) {
                self.lm
                    .embed_token(prompt_ids[p], &mut x[(p - start) * h..(p - start + 1) * h])?;
            }
        }
        {
            let [x, img] = self.arena.get_many_mut([b.lx, b.img])?;
            for p in image.clone().filter(|&p| p >= start) {
                let i = p - layout.image_at;
                x[(p - start) * h..(p - start + 1) * h].copy_from_slice(&img[i * h..(i + 1) * h]);
            }
        }
        self.lm_pass(start, n - start)?;
        {
            let [hidden, pre_h] = self.arena.get_many_mut([b.hidden, b.prefill_hidden])?;
            pre_h.copy_from_slice(hidden);
        }
        self.text_len_cached = Some(kept);
        rep.times.prefill_us = us(t);

        Ok(())
    }

    /// Runs the step's front (preprocess, vision, projector, prefill), then `tokens`
    /// plain greedy decode passes over `logit_rows` output rows each, feeding every chosen
    /// token back: the loop of a tokenizer with another answer length (binning, FAST, the
    /// RVQ baselines), for latency tables. The policy needs `extra_positions ≥ tokens`.
    pub fn bench_answer(
        &mut self,
        obs: &Observation<'_>,
        tokens: usize,
        logit_rows: usize,
    ) -> Result<StepReport> {
        let t_start = Instant::now();
        self.check(obs)?;
        let _flush = self.opts.flush_denormals.then(FlushDenormals::enable);
        let n = self.layout.prefill_len();
        if n + tokens > self.positions {
            return Err(RuntimeError::WrongSize {
                what: "benchmark answer tokens",
                got: tokens,
                expected: self.positions - n,
            });
        }
        let rows = logit_rows
            .min(self.lm.lm_head.rows())
            .min(self.heads * self.codes);
        let mut rep = StepReport::default();
        self.front(obs, &mut rep)?;
        let (b, h) = (self.b, self.lm.cfg.hidden);
        let first = self.vla.tokens.act_base as usize;
        let t_all = Instant::now();
        for i in 0..tokens {
            let t = Instant::now();
            let code = {
                let [hidden, logits] = self.arena.get_many_mut([b.hidden, b.logits])?;
                let row = &mut logits[..rows];
                self.lm.logits(&mut self.compute, hidden, first, row)?;
                argmax(row).ok_or(RuntimeError::NonFinite {
                    what: "logits",
                    index: i,
                })?
            };
            if i + 1 < tokens {
                self.lm
                    .embed_token((first + code) as u32, &mut self.arena.get_mut(b.lx)?[..h])?;
                self.visible[n + i] = true;
                self.lm_pass(n + i, 1)?;
            }
            if i < MAX_PASSES {
                rep.times.decode_us[i] = us(t);
            }
        }
        rep.times.decode_passes = tokens.min(MAX_PASSES);
        rep.times.decode_total_us = us(t_all);
        rep.times.total_us = us(t_start);
        Ok(rep)
    }

    /// Runs the LM on `count` positions from `start` (embeddings in `lm_x`), then the
    /// final norm of the last one into `hidden`.
    fn lm_pass(&mut self, start: usize, count: usize) -> Result<()> {
        let b = self.b;
        let h = self.lm.cfg.hidden;
        let [x, xn, q, a, g, u, attn, kc, vc, cos, sin, hidden] = self.arena.get_many_mut([
            b.lx, b.lxn, b.lq, b.la, b.lg, b.lu, b.lattn, b.kcache, b.vcache, b.cos, b.sin,
            b.hidden,
        ])?;
        let mut lb = LmBuffers {
            x,
            xn,
            q,
            a,
            g,
            u,
            attn,
        };
        let mut cache = KvCache {
            k: kc,
            v: vc,
            visible: &self.visible,
            cos,
            sin,
            positions: self.positions,
        };
        self.lm
            .forward(&mut self.compute, &mut lb, &mut cache, start, count)?;
        let last = &lb.x[(count - 1) * h..count * h];
        self.lm.final_norm(&self.compute, last, hidden)?;
        Ok(())
    }

    /// Stage outputs of the last step, for comparison with the reference: vision
    /// features `[tokens, hidden_v]`, image embeddings `[tokens, hidden]`, the final-norm
    /// hidden state at the prefill's last position, every decode pass's head logits
    /// `[passes, codes]`, the action ids (`head · codes + code`, left arm first) and the
    /// in-chunk deltas `[chunk_len, 14]`.
    pub fn stages(&self) -> Result<Stages<'_>> {
        let b = &self.b;
        Ok(Stages {
            vision: self.arena.get(b.vx)?,
            image_embeddings: self.arena.get(b.img)?,
            prefill_hidden: self.arena.get(b.prefill_hidden)?,
            step_logits: self.arena.get(b.logits)?,
            action_ids: self.arena.get(b.ids)?,
            deltas: self.arena.get(b.deltas)?,
            resized: self.arena.get(b.resized)?,
            prompt_ids: self.arena.get(b.prompt)?,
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

fn us(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e6
}

/// Index of the first largest value; `None` if any value is NaN.
fn argmax(x: &[f32]) -> Option<usize> {
    let mut best = 0;
    for (i, &v) in x.iter().enumerate() {
        if v.is_nan() {
            return None;
        }
        if v > x[best] {
            best = i;
        }
    }
    Some(best)
}
