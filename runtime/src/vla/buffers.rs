//! The policy's arena: every stage's buffers by name, sized once at load (llama2.c's
//! `RunState`). A buffer shared by two stages (the vision features, the LM's input
//! embeddings) is one arena buffer whose handle sits in both stages' structs.

use super::qwen2::LmHandles;
use super::siglip::VisionHandles;
use crate::arena::{ArenaLayout, Buf};
use crate::arena_buffers;

arena_buffers! {
    /// The camera frame on its way to patch rows.
    pub struct FrameBuffers / FrameHandles {
        /// Row scratch of the separable resize (`Preprocess::temp_len` bytes).
        resize_temp: u8,
        /// `[image_size, image_size, 3]` resized frame.
        resized: u8,
        /// `[tokens, 3 · patch²]` normalised patch rows.
        patches: f32,
    }
}

arena_buffers! {
    /// The image projector's input, hidden activations and output.
    pub struct ImageProjectionBuffers / ImageProjectionHandles {
        /// `[tokens, hidden_v]` vision features (the tower's output).
        features: f32,
        /// `[tokens, widest]` hidden activations (ping).
        a: f32,
        /// `[tokens, widest]` hidden activations (pong).
        b: f32,
        /// `[tokens, hidden]` image embeddings.
        embeddings: f32,
    }
}

arena_buffers! {
    /// The conversion module's table, computed once at load.
    pub struct ActionTableBuffers / ActionTableHandles {
        /// `[heads · codes, widest]` hidden activations (ping).
        a: f32,
        /// `[heads · codes, widest]` hidden activations (pong).
        b: f32,
        /// `[heads · codes, hidden]` the input embedding of every action id.
        table: f32,
    }
}

arena_buffers! {
    /// The prompt: its ids, the instruction kept for prefix reuse, and its embeddings.
    pub struct PromptBuffers / PromptHandles {
        /// `[prefill_len]` prompt token ids.
        ids: u32,
        /// `[text_len]` the instruction of the last prefill.
        cached_text: u32,
        /// `[prefill_len, hidden]` input embeddings (the LM's residual stream).
        embeddings: f32,
        /// `[tokens, hidden]` image embeddings.
        image: f32,
    }
}

arena_buffers! {
    /// One decode pass: the hidden state it starts from, the logits, the chosen ids, and
    /// the next pass's input embeddings.
    pub struct DecodeBuffers / DecodeHandles {
        /// `[hidden]` final-norm hidden state of the last position run.
        hidden: f32,
        /// `[passes, codes]` head-restricted logits of every pass.
        logits: f32,
        /// `[passes]` chosen action ids (`head · codes + code`).
        ids: u32,
        /// `[3, hidden]` the next pass's input embeddings (the LM's residual stream).
        embeddings: f32,
        /// `[heads · codes, hidden]` the conversion module's table.
        actions: f32,
        /// `[passes]` a speculative step's draft ids (`head · codes + code`; anything
        /// outside the slot's head ends the draft there).
        draft: u32,
    }
}

arena_buffers! {
    /// The M²Tok decoder's input and output.
    pub struct ChunkBuffers / ChunkHandles {
        /// `[passes]` action ids, left arm first.
        ids: u32,
        /// `[chunk_len, 14]` in-chunk deltas.
        deltas: f32,
    }
}

/// Every size the arena depends on, from the configs.
#[derive(Clone, Copy, Debug)]
pub struct PolicyDims {
    /// Resize scratch bytes.
    pub resize_temp: usize,
    /// Resized frame bytes.
    pub resized: usize,
    /// Patch values (`tokens × 3 · patch²`).
    pub patches: usize,
    /// Image tokens.
    pub image_tokens: usize,
    /// Vision width.
    pub vision_hidden: usize,
    /// Vision MLP width.
    pub vision_intermediate: usize,
    /// Vision attention scratch (f32).
    pub vision_attention: usize,
    /// Widest projector activation.
    pub projector_widest: usize,
    /// `heads × codes`: rows of the action table.
    pub action_ids: usize,
    /// LM width.
    pub hidden: usize,
    /// LM query width (`heads × head_dim`).
    pub q_width: usize,
    /// LM key/value width (`kv_heads × head_dim`).
    pub kv_width: usize,
    /// LM MLP width.
    pub intermediate: usize,
    /// LM layers.
    pub layers: usize,
    /// LM head width.
    pub head_dim: usize,
    /// Prefill positions.
    pub prefill: usize,
    /// KV-cache positions.
    pub positions: usize,
    /// LM attention scratch (f32).
    pub lm_attention: usize,
    /// Decode passes of one step.
    pub passes: usize,
    /// Codes per head.
    pub codes: usize,
    /// Instruction ids kept.
    pub text_len: usize,
    /// Values of one chunk of deltas.
    pub chunk_values: usize,
}

/// The handles of every stage, from one layout.
#[derive(Clone, Copy, Debug)]
pub struct PolicyHandles {
    /// Preprocessing.
    pub frame: FrameHandles,
    /// The vision tower.
    pub vision: VisionHandles,
    /// The image projector.
    pub image: ImageProjectionHandles,
    /// The conversion module's table.
    pub actions: ActionTableHandles,
    /// The prompt.
    pub prompt: PromptHandles,
    /// The LM and its KV cache.
    pub lm: LmHandles,
    /// Decoding.
    pub decode: DecodeHandles,
    /// The M²Tok decoder.
    pub chunk: ChunkHandles,
    /// `[hidden]` the hidden state at the prefill's last position, kept for comparison.
    pub prefill_hidden: Buf<f32>,
}

impl PolicyHandles {
    /// The layout of every buffer a step uses, and their handles.
    pub fn layout(d: &PolicyDims) -> (ArenaLayout, PolicyHandles) {
        let mut l = ArenaLayout::new();
        let (t, hv, h, n) = (d.image_tokens, d.vision_hidden, d.hidden, d.prefill);
        let proj_rows = t.max(d.action_ids) * d.projector_widest;
        let patches = l.add::<f32>("patches", d.patches);
        let vision_x = l.add::<f32>("vision_x", t * hv);
        let (pa, pb) = (l.add("proj_a", proj_rows), l.add("proj_b", proj_rows));
        let image = l.add::<f32>("image_embeddings", t * h);
        let lm_x = l.add::<f32>("lm_x", n * h);
        let hidden = l.add::<f32>("hidden", h);
        let actions = l.add::<f32>("action_embeddings", d.action_ids * h);
        let ids = l.add::<u32>("action_ids", d.passes);
        let frame = FrameHandles {
            resize_temp: l.add("resize_temp", d.resize_temp),
            resized: l.add("resized", d.resized),
            patches,
        };
        let vision = VisionHandles {
            patches,
            x: vision_x,
            xn: l.add("vision_xn", t * hv),
            q: l.add("vision_q", t * hv),
            k: l.add("vision_k", t * hv),
            v: l.add("vision_v", t * hv),
            a: l.add("vision_attn_out", t * hv),
            h: l.add("vision_mlp", t * d.vision_intermediate),
            attn: l.add("vision_attn_scratch", d.vision_attention),
        };
        let kv = d.layers * d.positions * d.kv_width;
        let lm = LmHandles {
            x: lm_x,
            xn: l.add("lm_xn", n * h),
            q: l.add("lm_q", n * d.q_width),
            a: l.add("lm_attn_out", n * d.q_width),
            g: l.add("lm_gate", n * d.intermediate),
            u: l.add("lm_up", n * d.intermediate),
            attn: l.add("lm_attn_scratch", d.lm_attention),
            k_cache: l.add("k_cache", kv),
            v_cache: l.add("v_cache", kv),
            rope_cos: l.add("rope_cos", d.positions * d.head_dim / 2),
            rope_sin: l.add("rope_sin", d.positions * d.head_dim / 2),
            hidden,
        };
        let handles = PolicyHandles {
            frame,
            vision,
            image: ImageProjectionHandles {
                features: vision_x,
                a: pa,
                b: pb,
                embeddings: image,
            },
            actions: ActionTableHandles {
                a: pa,
                b: pb,
                table: actions,
            },
            prompt: PromptHandles {
                ids: l.add("prompt_ids", n),
                cached_text: l.add("cached_text", d.text_len),
                embeddings: lm_x,
                image,
            },
            lm,
            decode: DecodeHandles {
                hidden,
                logits: l.add("step_logits", d.passes * d.codes),
                ids,
                embeddings: lm_x,
                actions,
                draft: l.add("draft_ids", d.passes),
            },
            chunk: ChunkHandles {
                ids,
                deltas: l.add("deltas", d.chunk_values),
            },
            prefill_hidden: l.add("prefill_hidden", h),
        };
        (l, handles)
    }
}
