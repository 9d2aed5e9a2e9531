//! AMX BF16 matrix products for prefill-sized inputs (x86-64 with AMX-TILE + AMX-BF16).
//!
//! Activations are rounded to bfloat16 and weights expanded to bfloat16; the tiles
//! accumulate in f32. So results equal the f32 product of the bf16-rounded operands up to
//! summation order, not the f32 product of the originals: callers opt in.
//!
//! AMX is used only after a probe in a forked child process has configured the tiles and
//! run one product correctly: a kernel that lacks permission or tile support then dies in
//! the child (SIGILL), not in the daemon.

use super::Matrix;
use crate::cpu::{Cap, Isa};
use crate::error::KernelError;
use crate::par::Par;
use crate::pool::SendPtr;

/// Rows of `x` per AMX block (two 16-row tiles).
const MB: usize = 32;
/// Weight rows per packed panel (two 16-column tiles).
const NB: usize = 32;
/// Depth of one tile step (32 bf16 = 64 bytes per tile row).
const KB: usize = 32;

fn round_up(v: usize, to: usize) -> usize {
    v.div_ceil(to) * to
}

/// Whether AMX BF16 can be used in this process: [`Isa::detect`] carries [`Cap::Amx`]
/// (CPU support, kernel permission, a passing probe, not refused by `M2TOK_AMX=0` and not
/// capped by `M2TOK_ISA`).
pub fn is_available() -> bool {
    Isa::detect().has(Cap::Amx)
}

/// The probe behind [`Cap::Amx`]: CPU flags, then one tile product in a forked child.
#[cfg(target_arch = "x86_64")]
pub(crate) fn probe() -> bool {
    probe::detect()
}

/// Packed-activation part of the scratch: `m` rows of depth `k` as whole bf16 tiles.
fn packed_a_len(m: usize, k: usize) -> usize {
    round_up(m, MB) * round_up(k, KB)
}

/// Per-thread part of the scratch: one weight panel (bf16 rows, then its VNNI form).
fn panel_len(k: usize) -> usize {
    2 * NB * round_up(k, KB)
}

/// Scratch (`u16` elements) that [`matmul`] needs when expanding the weights for `m` rows of depth `k` on
/// `threads` threads: the packed activations once, plus one weight panel per thread.
pub fn scratch_len(m: usize, k: usize, threads: usize) -> usize {
    packed_a_len(m, k) + threads.max(1) * panel_len(k)
}

/// The weights of an AMX product: expanded to bfloat16 tiles per call, or packed once.
#[derive(Clone, Copy)]
pub enum AmxWeights<'w> {
    /// Any stored type, expanded and laid out as tiles panel by panel during the call.
    Expand(&'w Matrix<'w>),
    /// Laid out as tiles at load ([`PackedWeights`]); bit-equal results to `Expand` of the
    /// matrix they were packed from.
    Packed(&'w PackedWeights),
}

impl AmxWeights<'_> {
    /// `(n, k)`: output width and depth.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            AmxWeights::Expand(w) => (w.rows(), w.cols()),
            AmxWeights::Packed(p) => (p.rows(), p.cols()),
        }
    }

    /// Scratch (`u16` elements) a product of `m` rows needs on `threads` threads: the
    /// packed activations, plus one weight panel per thread when expanding.
    pub fn scratch_len(&self, m: usize, threads: usize) -> usize {
        let k = self.shape().1;
        match self {
            AmxWeights::Expand(_) => scratch_len(m, k, threads),
            AmxWeights::Packed(_) => packed_scratch_len(m, k),
        }
    }
}

/// `y = x · wᵀ (+ bias)` through AMX BF16 tiles; shapes as in [`super::matmul`]. The
/// threads of `par` first pack the activations (row blocks split), then take disjoint
/// ranges of 32-row weight panels: two threads on one core's AMX unit overlap one
/// thread's weight streaming with the other's tiles. The result does not depend on the
/// thread count. `scratch` must hold [`AmxWeights::scratch_len`] elements.
#[allow(clippy::too_many_arguments)] // the product's operands, the threads and the scratch
pub fn matmul(
    mut par: Par<'_>,
    isa: Isa,
    w: AmxWeights<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx";
    let t = par.threads();
    let (n, k) = w.shape();
    crate::error::check(K, m > 0, "m must be positive")?;
    crate::error::check_len(K, "x", x.len(), m.saturating_mul(k))?;
    crate::error::check_len(K, "y", y.len(), m.saturating_mul(n))?;
    if let Some(b) = bias {
        crate::error::check_len(K, "bias", b.len(), n)?;
    }
    crate::error::check_scratch(K, scratch.len(), w.scratch_len(m, t))?;
    check_available(K, isa)?;
    let (a, panel_scratch) = scratch.split_at_mut(packed_a_len(m, k));
    let a = &mut a[..];
    if t == 1 {
        imp::pack_a(isa, x, m, k, a, 0..round_up(m, MB) / 16);
    } else {
        pack_a_on(par.reborrow(), isa, x, m, k, a)?;
    }
    let a: &[u16] = a;
    let n_panels = n.div_ceil(NB);
    let pl = panel_len(k);
    let ps = SendPtr(panel_scratch.as_mut_ptr());
    let out = SendPtr(y.as_mut_ptr());
    let work = |i: usize| {
        let r = crate::pool::split_range(n_panels, t, 1, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: the panel ranges of different threads are disjoint, so they write
        // disjoint columns of `y` (`m × n`, checked); thread i owns panel scratch i.
        unsafe {
            match w {
                AmxWeights::Expand(w) => {
                    let panel = std::slice::from_raw_parts_mut(ps.get().add(i * pl), pl);
                    imp::panels(isa, w, a, m, bias, out.get(), r, panel)
                }
                AmxWeights::Packed(p) => imp::packed_panels(p, a, m, bias, out.get(), r),
            }
        }
    };
    par.run(K, &work)
}

/// A weight matrix (`n × k`, any stored type) expanded to bfloat16 and laid out once as
/// the AMX tiles [`matmul`] reads ([`AmxWeights::Packed`]): panel after panel of 32 weight rows, each as
/// `2 · ⌈k/32⌉` VNNI tiles of 1 KiB (rows past `n` and depth past `k` zero). About
/// 2 bytes per weight; built at load so a product no longer expands and transposes its
/// weights on every call.
pub struct PackedWeights {
    n: usize,
    k: usize,
    tiles: super::huge_buffer::HugeBuffer,
}

impl PackedWeights {
    /// Packs `w`, the panels shared between the threads of `par` (packing is bound by
    /// memory traffic and page faults, which two threads overlap). Needs [`Cap::Amx`],
    /// since nothing else reads this layout.
    pub fn pack(mut par: Par<'_>, isa: Isa, w: &Matrix<'_>) -> Result<Self, KernelError> {
        const K: &str = "amx_pack_weights";
        check_available(K, isa)?;
        let (n, k) = (w.rows(), w.cols());
        let kp = round_up(k, KB);
        let panels = n.div_ceil(NB);
        let panel_len = NB * kp;
        let mut tiles = super::huge_buffer::HugeBuffer::zeroed(panels * panel_len).ok_or(
            KernelError::Memory {
                kernel: K,
                bytes: panels.saturating_mul(panel_len).saturating_mul(2),
            },
        )?;
        let t = par.threads();
        let mut rows = vec![0u16; t * panel_len];
        let all = SendPtr(tiles.as_mut_slice().as_mut_ptr());
        let rows_ptr = SendPtr(rows.as_mut_ptr());
        let job = |i: usize| {
            // SAFETY: thread i owns rows buffer i and the panels of its range, disjoint
            // parts of `rows` and `tiles`.
            let mine = unsafe {
                std::slice::from_raw_parts_mut(rows_ptr.get().add(i * panel_len), panel_len)
            };
            for p in crate::pool::split_range(panels, t, 1, i) {
                // SAFETY: as above: panel p belongs to this thread's range only.
                let panel = unsafe {
                    std::slice::from_raw_parts_mut(all.get().add(p * panel_len), panel_len)
                };
                imp::pack_panel(isa, w, p, mine, panel);
            }
        };
        par.run(K, &job)?;
        Ok(PackedWeights { n, k, tiles })
    }

    /// Output width `n` (weight rows).
    pub fn rows(&self) -> usize {
        self.n
    }

    /// Depth `k` (weight columns).
    pub fn cols(&self) -> usize {
        self.k
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.tiles.bytes()
    }

    /// Packed panel `p` as bf16 bits (`32 · ⌈k/32⌉ · 32` values).
    fn panel(&self, p: usize) -> &[u16] {
        let len = NB * round_up(self.k, KB);
        &self.tiles.as_slice()[p * len..(p + 1) * len]
    }

    /// Weight `(j, kk)` as bf16 bits read back from the tiles: the plain-index twin of
    /// the layout, for tests.
    pub fn get(&self, j: usize, kk: usize) -> Option<u16> {
        if j >= self.n || kk >= self.k {
            return None;
        }
        let (jj, t) = (j % NB, kk / KB);
        let (h, col) = (jj / 16, jj % 16);
        let (r, pair) = ((kk % KB) / 2, kk % 2);
        Some(self.panel(j / NB)[(t * 2 + h) * 512 + r * 32 + col * 2 + pair])
    }
}

/// Scratch (`u16` elements) that [`matmul`] on packed weights needs for `m` rows of depth `k`: the
/// packed activations.
pub fn packed_scratch_len(m: usize, k: usize) -> usize {
    packed_a_len(m, k)
}

/// Packs the activations on every thread of `par`, each a disjoint range of 16-row blocks.
fn pack_a_on(
    mut par: Par<'_>,
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    a: &mut [u16],
) -> Result<(), KernelError> {
    let t = par.threads();
    let blocks = round_up(m, MB) / 16;
    let per = 16 * round_up(k, KB);
    let a_ptr = SendPtr(a.as_mut_ptr());
    let pack = |i: usize| {
        let r = crate::pool::split_range(blocks, t, 1, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: each thread gets its own range of 16-row blocks inside `a`.
        let part = unsafe {
            std::slice::from_raw_parts_mut(a_ptr.get().add(r.start * per), r.len() * per)
        };
        let rows = m.saturating_sub(r.start * 16).min(r.len() * 16);
        let xs = x.get(r.start * 16 * k..).unwrap_or(&[]);
        imp::pack_a(isa, xs, rows, k, part, 0..r.len());
    };
    par.run("amx_pack_activations", &pack)
}

fn check_available(kernel: &'static str, isa: Isa) -> Result<(), KernelError> {
    if isa.has(Cap::Amx) {
        Ok(())
    } else {
        Err(KernelError::Unsupported {
            kernel,
            reason: "no usable AMX-BF16 under this instruction-set token",
        })
    }
}

mod pack;
#[cfg(target_arch = "x86_64")]
mod probe;
#[cfg(target_arch = "x86_64")]
mod tiles;

use pack as imp;
