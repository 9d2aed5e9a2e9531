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
use crate::cpu::Isa;
use crate::error::KernelError;
use crate::pool::SendPtr;
use std::sync::OnceLock;

/// Rows of `x` per AMX block (two 16-row tiles).
const MB: usize = 32;
/// Weight rows per packed panel (two 16-column tiles).
const NB: usize = 32;
/// Depth of one tile step (32 bf16 = 64 bytes per tile row).
const KB: usize = 32;

fn round_up(v: usize, to: usize) -> usize {
    v.div_ceil(to) * to
}

/// Whether AMX BF16 can be used in this process (CPU support, kernel permission, and a
/// successful probe). Set `M2TOK_AMX=0` to refuse it. Decided once per process.
pub fn is_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        if std::env::var("M2TOK_AMX").is_ok_and(|v| v == "0") {
            return false;
        }
        imp::detect()
    })
}

/// Packed-activation part of the scratch: `m` rows of depth `k` as whole bf16 tiles.
fn packed_a_len(m: usize, k: usize) -> usize {
    round_up(m, MB) * round_up(k, KB)
}

/// Per-thread part of the scratch: one weight panel (bf16 rows, then its VNNI form).
fn panel_len(k: usize) -> usize {
    2 * NB * round_up(k, KB)
}

/// Scratch (`u16` elements) that [`matmul_bf16`] needs for `m` rows of depth `k`.
pub fn scratch_len(m: usize, k: usize) -> usize {
    scratch_len_par(m, k, 1)
}

/// Scratch (`u16` elements) that [`matmul_bf16_par`] needs for `m` rows of depth `k` on
/// `threads` threads: the packed activations once, plus one weight panel per thread.
pub fn scratch_len_par(m: usize, k: usize, threads: usize) -> usize {
    packed_a_len(m, k) + threads.max(1) * panel_len(k)
}

/// `y = x · wᵀ (+ bias)` through AMX BF16 tiles; shapes as in [`super::matmul`].
/// `scratch` must hold at least [`scratch_len`]`(m, k)` elements.
pub fn matmul_bf16(
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx_bf16";
    super::check_shapes(K, w, x, m, bias, y)?;
    crate::error::check_scratch(K, scratch.len(), scratch_len(m, w.cols()))?;
    check_available(K)?;
    let k = w.cols();
    let (a, panel) = scratch.split_at_mut(packed_a_len(m, k));
    imp::pack_a(isa, x, m, k, a, 0..round_up(m, MB) / 16);
    let panels = w.rows().div_ceil(NB);
    // SAFETY: `y` is `m × n` (checked) and only this thread writes it.
    unsafe { imp::panels(isa, w, a, m, bias, y.as_mut_ptr(), 0..panels, panel) };
    Ok(())
}

/// [`matmul_bf16`] on every thread of `pool`: the threads first pack the activations
/// (row blocks split), then take disjoint ranges of 32-row weight panels. Two threads on
/// one core's AMX unit overlap one thread's weight streaming with the other's tiles.
/// `scratch` must hold at least [`scratch_len_par`]`(m, k, pool.threads())` elements.
#[allow(clippy::too_many_arguments)] // matmul_bf16 plus the pool: one argument more than clippy likes
pub fn matmul_bf16_par(
    pool: &mut crate::pool::ThreadPool,
    isa: Isa,
    w: &Matrix<'_>,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx_bf16_par";
    let t = pool.threads();
    super::check_shapes(K, w, x, m, bias, y)?;
    let k = w.cols();
    crate::error::check_scratch(K, scratch.len(), scratch_len_par(m, k, t))?;
    check_available(K)?;
    if t == 1 {
        return matmul_bf16(isa, w, x, m, bias, y, scratch);
    }
    let (a, panels_scratch) = scratch.split_at_mut(packed_a_len(m, k));
    pack_a_par(pool, isa, x, m, k, a).map_err(|_| panicked(K))?;
    let a: &[u16] = a;
    let n_panels = w.rows().div_ceil(NB);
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
    pool.run(&work).map_err(|_| panicked(K))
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
    /// Packs `w`. Needs AMX ([`is_available`]), since nothing else reads this layout.
    pub fn pack(isa: Isa, w: &Matrix<'_>) -> Result<Self, KernelError> {
        Self::pack_with(None, isa, w)
    }

    /// [`PackedWeights::pack`] with the panels shared between the threads of `pool`
    /// (packing is bound by memory traffic and page faults, which two threads overlap).
    pub fn pack_par(
        pool: &mut crate::pool::ThreadPool,
        isa: Isa,
        w: &Matrix<'_>,
    ) -> Result<Self, KernelError> {
        Self::pack_with(Some(pool), isa, w)
    }

    fn pack_with(
        pool: Option<&mut crate::pool::ThreadPool>,
        isa: Isa,
        w: &Matrix<'_>,
    ) -> Result<Self, KernelError> {
        const K: &str = "amx_pack_weights";
        check_available(K)?;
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
        let t = pool.as_ref().map_or(1, |p| p.threads());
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
                let panel = unsafe {
                    std::slice::from_raw_parts_mut(all.get().add(p * panel_len), panel_len)
                };
                imp::pack_panel(isa, w, p, mine, panel);
            }
        };
        match pool {
            Some(pool) => pool.run(&job).map_err(|_| panicked(K))?,
            None => job(0),
        }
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

/// Scratch (`u16` elements) that [`matmul_packed`] and [`matmul_packed_par`] need for
/// `m` rows of depth `k`: the packed activations.
pub fn packed_scratch_len(m: usize, k: usize) -> usize {
    packed_a_len(m, k)
}

/// `y = x · wᵀ (+ bias)` through AMX BF16 tiles on weights packed once; the result is
/// bit-equal to [`matmul_bf16`] on the matrix `w` was packed from. `scratch` must hold
/// [`packed_scratch_len`]`(m, k)` elements.
pub fn matmul_packed(
    isa: Isa,
    w: &PackedWeights,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    let k = check_packed("matmul_amx_packed", w, x, m, bias, y, scratch.len())?;
    let a = &mut scratch[..packed_a_len(m, k)];
    imp::pack_a(isa, x, m, k, a, 0..round_up(m, MB) / 16);
    // SAFETY: `y` is `m × n` (checked) and only this thread writes it.
    unsafe { imp::packed_panels(w, a, m, bias, y.as_mut_ptr(), 0..w.rows().div_ceil(NB)) };
    Ok(())
}

/// [`matmul_packed`] on every thread of `pool` (activations packed by row blocks, then
/// disjoint ranges of weight panels per thread); bit-equal to the one-thread result.
#[allow(clippy::too_many_arguments)] // matmul_packed plus the pool
pub fn matmul_packed_par(
    pool: &mut crate::pool::ThreadPool,
    isa: Isa,
    w: &PackedWeights,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut [u16],
) -> Result<(), KernelError> {
    const K: &str = "matmul_amx_packed_par";
    let t = pool.threads();
    if t == 1 {
        return matmul_packed(isa, w, x, m, bias, y, scratch);
    }
    let k = check_packed(K, w, x, m, bias, y, scratch.len())?;
    let a = &mut scratch[..packed_a_len(m, k)];
    pack_a_par(pool, isa, x, m, k, a).map_err(|_| panicked(K))?;
    let a: &[u16] = a;
    let n_panels = w.rows().div_ceil(NB);
    let out = SendPtr(y.as_mut_ptr());
    let work = |i: usize| {
        let r = crate::pool::split_range(n_panels, t, 1, i);
        if r.is_empty() {
            return;
        }
        // SAFETY: the panel ranges are disjoint, so the threads write disjoint columns.
        unsafe { imp::packed_panels(w, a, m, bias, out.get(), r) };
    };
    pool.run(&work).map_err(|_| panicked(K))
}

/// Packs the activations on every pool thread, each a disjoint range of 16-row blocks.
fn pack_a_par(
    pool: &mut crate::pool::ThreadPool,
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    a: &mut [u16],
) -> Result<(), crate::pool::PoolPanicked> {
    let t = pool.threads();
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
    pool.run(&pack)
}

/// The checks of a packed product: shapes, scratch and AMX; returns the depth `k`.
fn check_packed(
    kernel: &'static str,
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
    check_available(kernel)?;
    Ok(k)
}

fn panicked(kernel: &'static str) -> KernelError {
    KernelError::Shape {
        kernel,
        reason: "a pool thread panicked",
    }
}

fn check_available(kernel: &'static str) -> Result<(), KernelError> {
    if is_available() {
        Ok(())
    } else {
        Err(KernelError::Unsupported {
            kernel,
            reason: "no usable AMX-BF16",
        })
    }
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::{KB, MB, Matrix, NB, round_up};
    use crate::cpu::Isa;
    use crate::matmul::rows_to_bf16;
    use std::arch::asm;

    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;

    /// All eight tiles as 16 rows × 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    impl TileConfig {
        fn full() -> Self {
            let mut c = [0u8; 64];
            c[0] = 1; // palette 1
            for t in 0..8 {
                c[16 + 2 * t] = 64; // bytes per row (low byte of u16)
                c[48 + t] = 16; // rows
            }
            TileConfig(c)
        }
    }

    fn cpu_has_amx_bf16() -> bool {
        // CPUID.(EAX=7,ECX=0):EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE.
        let r = std::arch::x86_64::__cpuid_count(7, 0);
        (r.edx >> 22) & 1 == 1 && (r.edx >> 24) & 1 == 1
    }

    fn request_permission() -> bool {
        // SAFETY: arch_prctl with this request only changes the process's XSAVE permissions.
        unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            ) == 0
        }
    }

    /// One 16×16×32 product on known values; true when every element is right.
    fn self_test() -> bool {
        #[repr(C, align(64))]
        struct Buf<const N: usize>([u16; N]);
        let mut a = Buf([0u16; 16 * 32]);
        let mut b = Buf([0u16; 16 * 32]);
        for i in 0..16 {
            for kk in 0..32 {
                a.0[i * 32 + kk] = crate::dtype::f32_to_bf16(((i + kk) % 5) as f32 - 2.0);
            }
        }
        for r in 0..16 {
            for j in 0..16 {
                for p in 0..2 {
                    let kk = 2 * r + p;
                    b.0[r * 32 + 2 * j + p] =
                        crate::dtype::f32_to_bf16(((j * 3 + kk) % 7) as f32 - 3.0);
                }
            }
        }
        #[repr(C, align(64))]
        struct Out([f32; 256]);
        let mut c = Out([0.0; 256]);
        let cfg = TileConfig::full();
        // SAFETY: the tiles are configured before use and the buffers hold 16 rows of 64 bytes.
        unsafe {
            asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack));
            asm!(
                "tilezero tmm0",
                "tileloadd tmm4, [{a} + {s}*1]",
                "tileloadd tmm6, [{b} + {s}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tilestored [{c} + {s}*1], tmm0",
                "tilerelease",
                a = in(reg) a.0.as_ptr(),
                b = in(reg) b.0.as_ptr(),
                c = in(reg) c.0.as_mut_ptr(),
                s = in(reg) 64usize,
                options(nostack),
            );
        }
        for i in 0..16 {
            for j in 0..16 {
                let mut want = 0.0f32;
                for kk in 0..32 {
                    want += (((i + kk) % 5) as f32 - 2.0) * (((j * 3 + kk) % 7) as f32 - 3.0);
                }
                if c.0[i * 16 + j] != want {
                    return false;
                }
            }
        }
        true
    }

    pub(super) fn detect() -> bool {
        if !cpu_has_amx_bf16() {
            return false;
        }
        // Probe in a child: if tile use faults there, this process is unharmed.
        // SAFETY: the child only makes syscalls and runs allocation-free code before _exit.
        let pid = unsafe { libc::fork() };
        if pid < 0 {
            return false;
        }
        if pid == 0 {
            let ok = request_permission() && self_test();
            // SAFETY: _exit ends the child without running the parent's destructors.
            unsafe { libc::_exit(if ok { 0 } else { 1 }) };
        }
        let mut status = 0;
        // SAFETY: waiting for the child just forked.
        let waited = unsafe { libc::waitpid(pid, &mut status, 0) };
        waited == pid
            && libc::WIFEXITED(status)
            && libc::WEXITSTATUS(status) == 0
            && request_permission()
    }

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

    /// The VNNI repack of one B tile as a 16 × 16 transpose of 32-bit pairs.
    ///
    /// # Safety
    /// AVX-512F must be available; `src` must be readable for 16 rows of `stride` u16
    /// with 32 values from each row start, `dst` writable for 512 u16.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn vnni_tile_avx512(src: *const u16, stride: usize, dst: *mut u16) {
        use std::arch::x86_64::*;
        // SAFETY: bounds as the caller promises; unaligned loads and stores.
        unsafe {
            let mut a = [_mm512_setzero_si512(); 16];
            for (i, v) in a.iter_mut().enumerate() {
                *v = _mm512_loadu_si512(src.add(i * stride) as *const __m512i);
            }
            // Rows pairwise interleaved by 32 bits, then by 64 bits: register 4i + q then
            // holds, in each 128-bit lane L, column 4L + q of rows 4i .. 4i + 3.
            let mut b = [_mm512_setzero_si512(); 16];
            for i in 0..8 {
                b[2 * i] = _mm512_unpacklo_epi32(a[2 * i], a[2 * i + 1]);
                b[2 * i + 1] = _mm512_unpackhi_epi32(a[2 * i], a[2 * i + 1]);
            }
            let mut c = [_mm512_setzero_si512(); 16];
            for i in 0..4 {
                c[4 * i] = _mm512_unpacklo_epi64(b[4 * i], b[4 * i + 2]);
                c[4 * i + 1] = _mm512_unpackhi_epi64(b[4 * i], b[4 * i + 2]);
                c[4 * i + 2] = _mm512_unpacklo_epi64(b[4 * i + 1], b[4 * i + 3]);
                c[4 * i + 3] = _mm512_unpackhi_epi64(b[4 * i + 1], b[4 * i + 3]);
            }
            // A 4 × 4 transpose of 128-bit lanes finishes each output row 4L + q.
            let d = dst as *mut __m512i;
            for q in 0..4 {
                let d0 = _mm512_shuffle_i32x4::<0x44>(c[q], c[4 + q]);
                let d1 = _mm512_shuffle_i32x4::<0xEE>(c[q], c[4 + q]);
                let d2 = _mm512_shuffle_i32x4::<0x44>(c[8 + q], c[12 + q]);
                let d3 = _mm512_shuffle_i32x4::<0xEE>(c[8 + q], c[12 + q]);
                _mm512_storeu_si512(d.add(q), _mm512_shuffle_i32x4::<0x88>(d0, d2));
                _mm512_storeu_si512(d.add(4 + q), _mm512_shuffle_i32x4::<0xDD>(d0, d2));
                _mm512_storeu_si512(d.add(8 + q), _mm512_shuffle_i32x4::<0x88>(d1, d3));
                _mm512_storeu_si512(d.add(12 + q), _mm512_shuffle_i32x4::<0xDD>(d1, d3));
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
    pub(super) fn pack_panel(
        isa: Isa,
        w: &Matrix<'_>,
        p: usize,
        rows: &mut [u16],
        panel: &mut [u16],
    ) {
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
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F is present; `src` holds 16 rows of stride kp from
                    // offset t·KB with 32 values each, `tile` holds 512 values.
                    unsafe { vnni_tile_avx512(src.as_ptr(), kp, tile.as_mut_ptr()) };
                } else {
                    vnni_tile_scalar(src, kp, tile);
                }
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
        let _tiles = Tiles::configure();
        for p in panels {
            pack_panel(isa, w, p, rows, panel);
            // SAFETY: as this function's contract; `panel` holds the packed panel p.
            unsafe { panel_product(a, m, w.rows(), w.cols(), bias, y, p, panel) };
        }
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
        let _tiles = Tiles::configure();
        for p in panels {
            // SAFETY: as this function's contract; `w.panel(p)` is packed panel p.
            unsafe { panel_product(a, m, w.rows(), w.cols(), bias, y, p, w.panel(p)) };
        }
    }

    /// The tile configuration of this thread, released when dropped.
    struct Tiles;

    impl Tiles {
        /// Loads the configuration of eight 16 × 64-byte tiles. Callers have checked that
        /// AMX is available.
        fn configure() -> Self {
            let cfg = TileConfig::full();
            // SAFETY: AMX availability was checked by the caller; the config is valid.
            unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack)) };
            Tiles
        }
    }

    impl Drop for Tiles {
        fn drop(&mut self) {
            // SAFETY: releases the tile state configured in `configure`.
            unsafe { asm!("tilerelease", options(nostack)) };
        }
    }

    /// Activation tile rows fetched ahead of the one loaded: two k-steps (2 KiB per
    /// stream), which keeps the A tiles, streamed from L2, in L1 when the tile loads come.
    const PREFETCH_STEPS: usize = 2;

    /// One packed weight panel `p` against every 32-row block of `a`: columns
    /// `32p .. 32p + 32` (those below `n`) of `y` (`m × n`), plus bias.
    ///
    /// # Safety
    /// Tiles configured on this thread; `panel` holds `2 · kp / 32` VNNI tiles for depth
    /// `k`; `a` holds the packed activations of `m` rows; `y` is valid for `m · n` f32 and
    /// these columns are this thread's.
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel_product(
        a: &[u16],
        m: usize,
        n: usize,
        k: usize,
        bias: Option<&[f32]>,
        y: *mut f32,
        p: usize,
        panel: &[u16],
    ) {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        let steps = round_up(k, KB) / KB;
        let j0 = p * NB;
        let nv = (n - j0).min(NB);

        #[repr(C, align(64))]
        struct CBuf([f32; MB * NB]);
        let mut cbuf = CBuf([0.0; MB * NB]);
        // 16 rows of the panel's bias, the starting value of a directly stored block.
        let mut bbuf = CBuf([0.0; MB * NB]);
        if let Some(b) = bias
            && nv == NB
        {
            for r in 0..16 {
                bbuf.0[r * NB..(r + 1) * NB].copy_from_slice(&b[j0..j0 + NB]);
            }
        }
        let mut i0 = 0;
        while i0 < m {
            let mv = (m - i0).min(MB);
            // SAFETY: every tile read lies inside `a` (mp × kp) or `panel` (kp × NB), and
            // every store inside `cbuf` (MB × NB f32, row stride NB * 4 bytes) or inside
            // this panel's columns of y. Prefetches may point past `a`: they never fault.
            // A whole 32 × 32 block is stored straight into y; its accumulators start
            // from the bias rows instead of zero, so no copy-out pass is needed.
            let direct = mv == MB && nv == NB;
            unsafe {
                if direct && bias.is_some() {
                    let bb = bbuf.0.as_ptr();
                    asm!(
                        "tileloadd tmm0, [{b0} + {s}*1]",
                        "tileloadd tmm1, [{b1} + {s}*1]",
                        "tileloadd tmm2, [{b0} + {s}*1]",
                        "tileloadd tmm3, [{b1} + {s}*1]",
                        b0 = in(reg) bb,
                        b1 = in(reg) bb.add(16),
                        s = in(reg) NB * 4,
                        options(nostack),
                    );
                } else {
                    asm!(
                        "tilezero tmm0",
                        "tilezero tmm1",
                        "tilezero tmm2",
                        "tilezero tmm3",
                        options(nostack)
                    );
                }
                let a0s = a.as_ptr().add((i0 / 16) * steps * 512);
                let a1s = a0s.add(steps * 512);
                for t in 0..steps {
                    let a0 = a0s.add(t * 512);
                    let a1 = a1s.add(t * 512);
                    let ahead = PREFETCH_STEPS * 512;
                    for line in 0..16 {
                        let o = ahead + line * 32;
                        _mm_prefetch::<_MM_HINT_T0>(a0.wrapping_add(o) as *const i8);
                        _mm_prefetch::<_MM_HINT_T0>(a1.wrapping_add(o) as *const i8);
                    }
                    let b0 = panel.as_ptr().add(t * 2 * 512);
                    let b1 = b0.add(512);
                    asm!(
                        "tileloadd tmm4, [{a0} + {s}*1]",
                        "tileloadd tmm6, [{b0} + {s}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tileloadd tmm7, [{b1} + {s}*1]",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tileloadd tmm5, [{a1} + {s}*1]",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        a0 = in(reg) a0,
                        a1 = in(reg) a1,
                        b0 = in(reg) b0,
                        b1 = in(reg) b1,
                        s = in(reg) 64usize,
                        options(nostack),
                    );
                }
                // Into y (rows i0.., columns j0.., row stride n) or the block buffer.
                let (c, stride) = if direct {
                    (y.add(i0 * n + j0), n)
                } else {
                    (cbuf.0.as_mut_ptr(), NB)
                };
                asm!(
                    "tilestored [{c0} + {sc}*1], tmm0",
                    "tilestored [{c1} + {sc}*1], tmm1",
                    "tilestored [{c2} + {sc}*1], tmm2",
                    "tilestored [{c3} + {sc}*1], tmm3",
                    c0 = in(reg) c,
                    c1 = in(reg) c.add(16),
                    c2 = in(reg) c.add(16 * stride),
                    c3 = in(reg) c.add(16 * stride + 16),
                    sc = in(reg) stride * 4,
                    options(nostack),
                );
            }
            if direct {
                i0 += mv;
                continue;
            }
            for i in 0..mv {
                // SAFETY: row i0 + i < m, columns j0 .. j0 + nv < n: inside `y`, and
                // these columns belong to this call's panels only.
                let out = unsafe { std::slice::from_raw_parts_mut(y.add((i0 + i) * n + j0), nv) };
                let c = &cbuf.0[i * NB..i * NB + nv];
                match bias {
                    Some(b) => {
                        for ((o, &cv), &bv) in out.iter_mut().zip(c).zip(&b[j0..j0 + nv]) {
                            *o = cv + bv;
                        }
                    }
                    None => out.copy_from_slice(c),
                }
            }
            i0 += mv;
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::Matrix;
    use crate::cpu::Isa;

    pub(super) fn detect() -> bool {
        false
    }

    pub(super) fn pack_panel(
        _isa: Isa,
        _w: &Matrix<'_>,
        _p: usize,
        _rows: &mut [u16],
        _panel: &mut [u16],
    ) {
    }

    /// # Safety
    /// Never called: AMX is unavailable off x86-64.
    pub(super) unsafe fn packed_panels(
        _w: &super::PackedWeights,
        _a: &[u16],
        _m: usize,
        _bias: Option<&[f32]>,
        _y: *mut f32,
        _panels: std::ops::Range<usize>,
    ) {
    }

    pub(super) fn pack_a(
        _isa: Isa,
        _x: &[f32],
        _m: usize,
        _k: usize,
        _a: &mut [u16],
        _blocks: std::ops::Range<usize>,
    ) {
    }

    /// # Safety
    /// Never called: AMX is unavailable off x86-64.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panels(
        _isa: Isa,
        _w: &Matrix<'_>,
        _a: &[u16],
        _m: usize,
        _bias: Option<&[f32]>,
        _y: *mut f32,
        _panels: std::ops::Range<usize>,
        _scratch: &mut [u16],
    ) {
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::imp::{vnni_tile_avx512, vnni_tile_scalar};

    #[test]
    fn vnni_repack_matches_its_scalar_twin() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        for stride in [32usize, 40, 96, 928] {
            let src: Vec<u16> = (0..16 * stride + 32)
                .map(|i| (i * 7919 % 65521) as u16)
                .collect();
            let (mut want, mut got) = (vec![0u16; 512], vec![0u16; 512]);
            vnni_tile_scalar(&src, stride, &mut want);
            // SAFETY: AVX-512F checked; src holds 16 rows of `stride` plus 32 values.
            unsafe { vnni_tile_avx512(src.as_ptr(), stride, got.as_mut_ptr()) };
            assert_eq!(want, got, "stride {stride}");
        }
    }
}
