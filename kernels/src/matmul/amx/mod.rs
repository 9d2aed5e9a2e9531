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
pub(crate) fn probe() -> bool {
    detect()
}

/// Packed-activation part of the scratch: `m` rows of depth `k` as whole bf16 tiles.
fn packed_a_len(m: usize, k: usize) -> usize {
    round_up(m, MB) * round_up(k, KB)
}

/// Per-thread part of the scratch: one weight panel (bf16 rows, then its VNNI form).
fn panel_len(k: usize) -> usize {
    2 * NB * round_up(k, KB)
}

/// Scratch (`u16` elements) that [`matmul_bf16`] needs for `m` rows of depth `k` on
/// `threads` threads: the packed activations once, plus one weight panel per thread.
pub fn scratch_len(m: usize, k: usize, threads: usize) -> usize {
    packed_a_len(m, k) + threads.max(1) * panel_len(k)
}

/// `y = x · wᵀ (+ bias)` through AMX BF16 tiles; shapes as in [`super::matmul`]. On
/// several threads, they first pack the activations (row blocks split), then take
/// disjoint ranges of 32-row weight panels: two threads on one core's AMX unit overlap
/// one thread's weight streaming with the other's tiles. `scratch` must hold at least
/// [`scratch_len`]`(m, k, par.threads())` elements.
#[allow(clippy::too_many_arguments)] // the product's operands, the threads and the scratch
pub fn matmul_bf16(
    mut par: Par<'_>,
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx_bf16";
    let t = par.threads();
    super::check_shapes(K, w, x, m, bias, y)?;
    let k = w.cols();
    crate::error::check_scratch(K, scratch.len(), scratch_len(m, k, t))?;
    check_available(K, isa)?;
    let (a, panels_scratch) = scratch.split_at_mut(packed_a_len(m, k));
    let n_panels = w.rows().div_ceil(NB);
    if t == 1 {
        imp::pack_a(isa, x, m, k, a, 0..round_up(m, MB) / 16);
        // SAFETY: `y` is `m × n` (checked) and only this thread writes it.
        unsafe {
            imp::panels(
                isa,
                w,
                a,
                m,
                bias,
                y.as_mut_ptr(),
                0..n_panels,
                panels_scratch,
            )
        };
        return Ok(());
    }
    pack_a_on(par.reborrow(), isa, x, m, k, a)?;
    let a: &[u16] = a;
    let pl = panel_len(k);
    let ps = SendPtr(panels_scratch.as_mut_ptr());
    let out = SendPtr(y.as_mut_ptr());
    let work = |i: usize| {
        let r = crate::pool::split_range(n_panels, t, 1, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: thread i owns panel scratch i; the panel ranges are disjoint, so the
        // threads write disjoint columns of `y`.
        unsafe {
            let panel = std::slice::from_raw_parts_mut(ps.get().add(i * pl), pl);
            imp::panels(isa, w, a, m, bias, out.get(), r, panel);
        }
    };
    par.run(K, &work)
}

/// A weight matrix (`n × k`, any stored type) expanded to bfloat16 and laid out once as
/// the AMX tiles [`matmul_packed`] reads: panel after panel of 32 weight rows, each as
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

/// Scratch (`u16` elements) that [`matmul_packed`] needs for `m` rows of depth `k`: the
/// packed activations.
pub fn packed_scratch_len(m: usize, k: usize) -> usize {
    packed_a_len(m, k)
}

/// `y = x · wᵀ (+ bias)` through AMX BF16 tiles on weights packed once (activations
/// packed by row blocks, then disjoint ranges of weight panels per thread of `par`); the
/// result is bit-equal to [`matmul_bf16`] on the matrix `w` was packed from, on any
/// number of threads. `scratch` must hold [`packed_scratch_len`]`(m, k)` elements.
#[allow(clippy::too_many_arguments)] // the product's operands, the threads and the scratch
pub fn matmul_packed(
    mut par: Par<'_>,
    isa: Isa,
    w: &PackedWeights,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx_packed";
    let k = check_packed(K, isa, w, x, m, bias, y, scratch.len())?;
    let a = &mut scratch[..packed_a_len(m, k)];
    let n_panels = w.rows().div_ceil(NB);
    let t = par.threads();
    if t == 1 {
        imp::pack_a(isa, x, m, k, a, 0..round_up(m, MB) / 16);
        // SAFETY: `y` is `m × n` (checked) and only this thread writes it.
        unsafe { imp::packed_panels(w, a, m, bias, y.as_mut_ptr(), 0..n_panels) };
        return Ok(());
    }
    pack_a_on(par.reborrow(), isa, x, m, k, a)?;
    let a: &[u16] = a;
    let out = SendPtr(y.as_mut_ptr());
    let work = |i: usize| {
        let r = crate::pool::split_range(n_panels, t, 1, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: the panel ranges are disjoint, so the threads write disjoint columns.
        unsafe { imp::packed_panels(w, a, m, bias, out.get(), r) };
    };
    par.run(K, &work)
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

/// The checks of a packed product: shapes, scratch and AMX; returns the depth `k`.
#[allow(clippy::too_many_arguments)] // the product's operands and the scratch length
fn check_packed(
    kernel: &'static str,
    isa: Isa,
    w: &PackedWeights,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &[f32],
    scratch_len: usize,
) -> Result<usize, KernelError> {
    let (n, k) = (w.rows(), w.cols());
    crate::error::check(kernel, m > 0, "m must be positive")?;
    crate::error::check_len(kernel, "x", x.len(), m.saturating_mul(k))?;
    crate::error::check_len(kernel, "y", y.len(), m.saturating_mul(n))?;
    if let Some(b) = bias {
        crate::error::check_len(kernel, "bias", b.len(), n)?;
    }
    crate::error::check_scratch(kernel, scratch_len, packed_scratch_len(m, k))?;
    check_available(kernel, isa)?;
    Ok(k)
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

#[cfg(target_arch = "x86_64")]
mod probe;
#[cfg(target_arch = "x86_64")]
mod tiles;
#[cfg(target_arch = "x86_64")]
use probe::detect;
#[cfg(target_arch = "x86_64")]
use tiles as imp;

#[cfg(not(target_arch = "x86_64"))]
mod portable;
#[cfg(not(target_arch = "x86_64"))]
use portable as imp;
#[cfg(not(target_arch = "x86_64"))]
use portable::detect;
