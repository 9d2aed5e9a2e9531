//! Camera frame → vision-tower input, bit-exact with what the reference does: PIL's
//! `Image.resize(BICUBIC)` on the u8 frame (as Hugging Face's `SiglipImageProcessor`
//! calls it), then `× 1/255`, then `(x − mean) / std`, laid out directly as the rows of
//! the patch-embedding product.
//!
//! PIL resamples separably, horizontal pass first, each pass with fixed-point weights
//! (22 fractional bits) and a u8 result; the filter support widens by the downscale
//! factor (antialiasing). The weights are computed once for the configured frame size.

use crate::error::{Result, RuntimeError};

/// Fractional bits of PIL's 8-bit-per-channel resampling weights.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's bicubic kernel (a = −0.5), support 2.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Fixed-point weights of one resampling pass: output `i` reads inputs
/// `start[i] .. start[i] + len[i]` with weights `w[i * taps ..]`.
#[derive(Clone, Debug)]
struct Pass {
    taps: usize,
    start: Vec<usize>,
    len: Vec<usize>,
    w: Vec<i32>,
}

impl Pass {
    /// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc` for `n_in → n_out`.
    fn new(n_in: usize, n_out: usize) -> Pass {
        let scale = n_in as f64 / n_out as f64;
        let filterscale = scale.max(1.0);
        let support = 2.0 * filterscale;
        let taps = support.ceil() as usize * 2 + 1;
        let mut p = Pass {
            taps,
            start: vec![0; n_out],
            len: vec![0; n_out],
            w: vec![0; n_out * taps],
        };
        let mut k = vec![0.0f64; taps];
        for o in 0..n_out {
            let center = (o as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C's (int) cast truncates toward zero; then clamp as PIL does.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(n_in as i64) as usize;
            let n = hi.saturating_sub(lo).min(taps);
            let mut total = 0.0;
            for (x, kx) in k.iter_mut().enumerate().take(n) {
                *kx = bicubic((x as f64 + lo as f64 - center + 0.5) * ss);
                total += *kx;
            }
            for (x, kx) in k.iter().enumerate().take(n) {
                let v = if total != 0.0 { kx / total } else { *kx };
                let f = v * (1u32 << PRECISION_BITS) as f64;
                p.w[o * taps + x] = if v < 0.0 {
                    (-0.5 + f) as i32
                } else {
                    (0.5 + f) as i32
                };
            }
            p.start[o] = lo;
            p.len[o] = n;
        }
        p
    }

    /// One output value from `read(i)` of the inputs, rounded and clipped to u8.
    #[inline]
    fn apply(&self, o: usize, read: impl Fn(usize) -> u8) -> u8 {
        let mut acc: i32 = 1 << (PRECISION_BITS - 1);
        let w = &self.w[o * self.taps..o * self.taps + self.len[o]];
        for (x, &wx) in w.iter().enumerate() {
            acc = acc.wrapping_add(read(self.start[o] + x) as i32 * wx);
        }
        (acc >> PRECISION_BITS).clamp(0, 255) as u8
    }
}

/// Resizes `width × height` RGB frames to `size × size` and normalises them into patch
/// rows. Built once per frame size; [`Preprocess::run`] allocates nothing.
#[derive(Clone, Debug)]
pub struct Preprocess {
    width: usize,
    height: usize,
    size: usize,
    patch: usize,
    horizontal: Pass,
    vertical: Pass,
    mean: [f32; 3],
    inv_std: [f32; 3],
}

impl Preprocess {
    /// For frames of `width × height` pixels, a tower input of `size × size` pixels cut
    /// into `patch × patch` patches, and per-channel `mean`/`std`.
    pub fn new(
        width: usize,
        height: usize,
        size: usize,
        patch: usize,
        mean: &[f32],
        std: &[f32],
    ) -> Result<Self> {
        if width == 0 || height == 0 || size == 0 || patch == 0 || !size.is_multiple_of(patch) {
            return Err(RuntimeError::WrongModel(format!(
                "frame {width}×{height} → {size} px in {patch} px patches is not a valid geometry"
            )));
        }
        if mean.len() != 3 || std.len() != 3 || std.iter().any(|&s| s == 0.0 || !s.is_finite()) {
            return Err(RuntimeError::WrongModel(
                "image mean/std must have 3 finite channels, std non-zero".into(),
            ));
        }
        Ok(Preprocess {
            width,
            height,
            size,
            patch,
            horizontal: Pass::new(width, size),
            vertical: Pass::new(height, size),
            mean: [mean[0], mean[1], mean[2]],
            inv_std: [1.0 / std[0], 1.0 / std[1], 1.0 / std[2]],
        })
    }

    /// Frame bytes expected by [`Preprocess::run`] (`height × width × 3`).
    pub fn frame_len(&self) -> usize {
        self.width * self.height * 3
    }

    /// Length of the intermediate u8 buffer (`height × size × 3`).
    pub fn temp_len(&self) -> usize {
        self.height * self.size * 3
    }

    /// Length of the resized u8 image (`size × size × 3`).
    pub fn resized_len(&self) -> usize {
        self.size * self.size * 3
    }

    /// Patch rows × values per row: `(size/patch)²` × `3 · patch²`.
    pub fn patches_shape(&self) -> (usize, usize) {
        let n = self.size / self.patch;
        (n * n, 3 * self.patch * self.patch)
    }

    /// Resizes `frame` (u8 RGB, row-major `height × width × 3`) into `resized`
    /// (`size × size × 3`) through `temp`, exactly as PIL does.
    pub fn resize(&self, frame: &[u8], temp: &mut [u8], resized: &mut [u8]) -> Result<()> {
        if frame.len() != self.frame_len() {
            return Err(RuntimeError::WrongSize {
                what: "camera frame bytes",
                got: frame.len(),
                expected: self.frame_len(),
            });
        }
        let (w, s) = (self.width, self.size);
        let temp = &mut temp[..self.temp_len()];
        for y in 0..self.height {
            let row = &frame[y * w * 3..(y + 1) * w * 3];
            for x in 0..s {
                for c in 0..3 {
                    temp[(y * s + x) * 3 + c] = self.horizontal.apply(x, |i| row[i * 3 + c]);
                }
            }
        }
        let resized = &mut resized[..self.resized_len()];
        for y in 0..s {
            for x in 0..s {
                for c in 0..3 {
                    resized[(y * s + x) * 3 + c] =
                        self.vertical.apply(y, |i| temp[(i * s + x) * 3 + c]);
                }
            }
        }
        Ok(())
    }

    /// Normalises a resized image into patch rows: row `py · n + px` holds the patch's
    /// values in `(channel, row, column)` order, the layout of a Conv2d weight
    /// `[hidden, 3, patch, patch]` flattened.
    pub fn patches(&self, resized: &[u8], out: &mut [f32]) -> Result<()> {
        let (rows, per) = self.patches_shape();
        if out.len() < rows * per || resized.len() < self.resized_len() {
            return Err(RuntimeError::WrongSize {
                what: "patch buffer",
                got: out.len(),
                expected: rows * per,
            });
        }
        let (s, p, n) = (self.size, self.patch, self.size / self.patch);
        let scale = 1.0f32 / 255.0;
        for py in 0..n {
            for px in 0..n {
                let row = &mut out[(py * n + px) * per..(py * n + px + 1) * per];
                for c in 0..3 {
                    for dy in 0..p {
                        for dx in 0..p {
                            let v = resized[((py * p + dy) * s + px * p + dx) * 3 + c] as f32;
                            row[(c * p + dy) * p + dx] =
                                (v * scale - self.mean[c]) * self.inv_std[c];
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_of_each_output_sum_to_one_in_fixed_point() {
        for (n_in, n_out) in [(640, 224), (480, 224), (224, 224), (100, 224), (7, 3)] {
            let p = Pass::new(n_in, n_out);
            for o in 0..n_out {
                let s: i64 = p.w[o * p.taps..o * p.taps + p.len[o]]
                    .iter()
                    .map(|&w| w as i64)
                    .sum();
                // Rounding each weight moves the sum by at most half a unit per tap.
                assert!(
                    (s - (1 << PRECISION_BITS)).abs() <= p.taps as i64,
                    "{n_in}->{n_out} o={o}"
                );
            }
        }
    }

    #[test]
    fn constant_frame_stays_constant() {
        let pre = Preprocess::new(64, 48, 28, 14, &[0.5; 3], &[0.5; 3]).unwrap();
        let frame = vec![200u8; pre.frame_len()];
        let mut temp = vec![0; pre.temp_len()];
        let mut out = vec![0; pre.resized_len()];
        pre.resize(&frame, &mut temp, &mut out).unwrap();
        assert!(out.iter().all(|&v| v == 200));
        let (r, per) = pre.patches_shape();
        let mut patches = vec![0.0; r * per];
        pre.patches(&out, &mut patches).unwrap();
        let want = (200.0 / 255.0 - 0.5) / 0.5;
        assert!(patches.iter().all(|&v| (v - want).abs() < 1e-6));
    }

    #[test]
    fn wrong_frame_size_is_refused() {
        let pre = Preprocess::new(64, 48, 28, 14, &[0.5; 3], &[0.5; 3]).unwrap();
        let mut temp = vec![0; pre.temp_len()];
        let mut out = vec![0; pre.resized_len()];
        assert!(pre.resize(&[0; 10], &mut temp, &mut out).is_err());
    }
}
