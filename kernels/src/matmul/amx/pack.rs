//! Packing activations and weights into AMX tiles (portable code: on x86-64 the weight
//! tiles' transpose has an AVX-512 form), and the loops over weight panels that call the
//! tile product in `tiles.rs`.

use super::{KB, Matrix, NB, round_up};
use crate::cpu::Isa;
use crate::matmul::rows_to_bf16;

/// Scalar twin of [`vnni_tile_avx512`]: tile row `r` holds, for each of the 16 source
/// rows `j`, the pair of values `(src[j][2r], src[j][2r + 1])` (bf16 bits).
pub(super) fn vnni_tile_scalar(src: &[u16], stride: usize, tile: &mut [u16]) {
    for r in 0..16 {
        for j in 0..16 {
            tile[r * 32 + 2 * j] = src[j * stride + 2 * r];
            tile[r * 32 + 2 * j + 1] = src[j * stride + 2 * r + 1];
        }
    }
}

/// Packs 16-row blocks `blocks` of `x` (`m` valid rows of depth `k`, relative to the
/// first block) as bf16 tiles: tile (block b, k-step t) is 16 rows × 32 values,
/// contiguous (1 KiB) at `(b · steps + t) · 512`, rows past `m` and depth past `k` zero,
/// so every tile load reads one contiguous block.
pub(super) fn pack_a(
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    a: &mut [u16],
    blocks: std::ops::Range<usize>,
) {
    let steps = round_up(k, KB) / KB;
    for b in blocks {
        for r in 0..16 {
            let i = b * 16 + r;
            for t in 0..steps {
                let at = (b * steps + t) * 512 + r * KB;
                let dst = &mut a[at..at + KB];
                if i < m {
                    let (lo, hi) = (t * KB, ((t + 1) * KB).min(k));
                    crate::elementwise::f32_to_bf16_slice(
                        isa,
                        &x[i * k + lo..i * k + hi],
                        &mut dst[..hi - lo],
                    );
                    dst[hi - lo..].fill(0);
                } else {
                    dst.fill(0);
                }
            }
        }
    }
}

/// Packs weight panel `p` (rows `32p .. 32p + 32` of `w`) as `2 · steps` VNNI tiles
/// into `panel` (`NB · kp` values): for k-step t and column tile h, tile row r holds
/// the pairs `(w[j, 32t + 2r], w[j, 32t + 2r + 1])` of its 16 columns j; rows past
/// `w.rows()` and depth past `w.cols()` are zero. `rows` is `NB · kp` of workspace.
pub(super) fn pack_panel(isa: Isa, w: &Matrix<'_>, p: usize, rows: &mut [u16], panel: &mut [u16]) {
    let (n, k) = (w.rows(), w.cols());
    let kp = round_up(k, KB);
    let j0 = p * NB;
    let nv = (n - j0).min(NB);
    for jj in 0..NB {
        let dst = &mut rows[jj * kp..(jj + 1) * kp];
        if jj < nv {
            rows_to_bf16(isa, w, j0 + jj, &mut dst[..k]);
            dst[k..].fill(0);
        } else {
            dst.fill(0);
        }
    }
    for t in 0..kp / KB {
        for h in 0..2 {
            let tile = &mut panel[(t * 2 + h) * 512..(t * 2 + h + 1) * 512];
            let src = &rows[h * 16 * kp + t * KB..];
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: AVX-512F is present; `src` holds 16 rows of stride kp from
                // offset t·KB with 32 values each, `tile` holds 512 values.
                unsafe { super::tiles::vnni_tile_avx512(src.as_ptr(), kp, tile.as_mut_ptr()) };
                continue;
            }
            vnni_tile_scalar(src, kp, tile);
        }
    }
}

/// Runs the weight panels `panels` (32 weight rows each) against the packed
/// activations `a` and writes their columns of `y` (`m × w.rows()`, plus bias),
/// packing each panel into `scratch` first.
///
/// # Safety
/// AMX must be available (checked by the caller); `y` must be valid for `m · w.rows()`
/// f32 and no other thread may touch the columns of these panels meanwhile.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panels(
    isa: Isa,
    w: &Matrix<'_>,
    a: &[u16],
    m: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    panels: std::ops::Range<usize>,
    scratch: &mut [u16],
) {
    let kp = round_up(w.cols(), KB);
    let (rows, panel) = scratch.split_at_mut(NB * kp);
    let panel = &mut panel[..NB * kp];
    #[cfg(target_arch = "x86_64")]
    let _tiles = super::tiles::Tiles::configure();
    for p in panels {
        pack_panel(isa, w, p, rows, panel);
        // SAFETY: as this function's contract; `panel` holds the packed panel p.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            super::tiles::panel_product(a, m, w.rows(), w.cols(), bias, y, p, panel)
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (a, m, bias, y); // no AMX here: the caller's check never lets a call through
}

/// [`panels`] on weights packed once ([`super::PackedWeights`]).
///
/// # Safety
/// As [`panels`].
pub(super) unsafe fn packed_panels(
    w: &super::PackedWeights,
    a: &[u16],
    m: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    panels: std::ops::Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    {
        let _tiles = super::tiles::Tiles::configure();
        for p in panels {
            // SAFETY: as this function's contract; `w.panel(p)` is packed panel p.
            unsafe {
                super::tiles::panel_product(a, m, w.rows(), w.cols(), bias, y, p, w.panel(p))
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (w, a, m, bias, y, panels); // no AMX here: never called
}
