//! What a policy is loaded with and what a step takes and reports.

use m2tok_kernels::Isa;

/// Most LM passes one step can make (prefill, then one per generated token or forced
/// group); sizes the timing table. 256: a 16-step chunk at one latent step per 2 action
/// steps is 2 arms × 8 × 8 heads = 128 action tokens.
pub const MAX_PASSES: usize = 256;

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
    /// Route products of BF16 weights (vision, projector, M²Tok's BF16 layers, a BF16
    /// LM's prefill and decode) through AVX-512 BF16 `vdpbf16ps` when the CPU has it and
    /// AMX does not take them (AMD Zen 4 and later): about twice the f32 FMA path's speed
    /// for many rows, and like AMX it rounds those products' inputs to bfloat16. Every
    /// row is computed alone, so a speculative verify pass reads the weights once.
    pub bf16_dot: bool,
    /// Quantize the activations of decode-sized products (≤ 4 rows) with Q8_0/Q4_0 weights
    /// to int8 per 32-value block and use integer dot products (VNNI, AVX2 `vpmaddubsw`,
    /// NEON `sdot`: `m2tok_kernels::matmul::int8::Int8Kernel`; ignored only on the scalar
    /// path; no effect on F32/F16/BF16 weights). On by default, as in llama.cpp's
    /// quantized products: 1.5–2× faster decode; results differ from the F32-activation
    /// path by the activations' 8-bit rounding, at the same token agreement with the
    /// reference (reported by `tools/vla/compare_rust.py`).
    pub int8_activations: bool,
    /// With `int8_activations`, also quantize the activations of many-row products
    /// (prefill, vision, projector) with Q8_0/Q4_0 weights: `None` (default) where the
    /// int8 kernel beats the f32 one (every vector kernel but plain NEON's:
    /// `m2tok_kernels::matmul::int8::gemm_pays`), `Some(on)` to force it either way.
    /// AMX, where on, still takes products of 32+ rows.
    pub int8_many_rows: Option<bool>,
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
    /// Where a step's draft of the answer comes from for exact speculative decoding
    /// ([`Drafter`]); the ids and chunk are bit-identical to plain decoding either way.
    pub drafter: Drafter,
    /// Most action slots one verify pass decides (a draft of `max_draft − 1` tokens and
    /// the decided one); 1 is plain decoding.
    pub max_draft: usize,
    /// Switch drafts off for a while when they stop paying (too few slots per pass, or
    /// slower per slot than plain decoding); on by default. Off, every step after the
    /// first is drafted: what measuring a drafter's own acceptance needs.
    pub draft_fallback: bool,
    /// Kernel instruction set.
    pub isa: Isa,
}

/// The source of a step's draft answer for speculative decoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Drafter {
    /// Plain greedy decoding, one pass per action token.
    Off,
    /// The previous step's own ids (a robot's next chunk is usually close to the last).
    PreviousAnswer,
    /// The previous chunk's actions not executed yet when the observation was captured
    /// ([`super::Policy::set_executed`]), continued to a whole chunk by holding its last
    /// action, re-anchored at the new joints and encoded by the M²Tok encoder.
    MotionHold,
    /// The same, continued at the previous chunk's last velocity (constant velocity).
    MotionVelocity,
    /// Jacobi (fixed-point) iteration, as PD-VLA decodes: the previous answer to start,
    /// then after each verify pass the slots behind its first mismatch are re-drafted
    /// with that pass's own choices there, at a fixed window of `max_draft` slots.
    Jacobi,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions {
            frame_width: 640,
            frame_height: 480,
            threads: 2,
            amx: false,
            bf16_dot: false,
            int8_activations: true,
            int8_many_rows: None,
            pack_amx_weights: true,
            flush_denormals: true,
            reuse_text_prefix: true,
            extra_positions: 0,
            joint_abs_max: 2.0 * std::f32::consts::PI,
            drafter: Drafter::Off,
            max_draft: 16,
            draft_fallback: true,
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
    /// What speculative decoding did (drafted and accepted tokens; zeros when plain).
    pub spec: super::decode::SpecCounts,
}
