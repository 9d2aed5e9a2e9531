//! The plain twin: integer dot product per block, f32 scale per block.

use super::*;

/// Q8_0 or Q4_0 weight value `i` of row `j`, as an integer.
fn weight(w: &Matrix<'_>, j: usize, i: usize) -> (i32, f32) {
    let nb = w.cols() / QK;
    match w.data() {
        WeightData::Q8_0(d) => {
            let b: &BlockQ8_0 = &d[j * nb + i / QK];
            (b.qs[i % QK] as i32, f16_to_f32(b.d))
        }
        WeightData::Q4_0(d) => {
            let b: &BlockQ4_0 = &d[j * nb + i / QK];
            let v = i % QK;
            let q = if v < 16 {
                b.qs[v] & 15
            } else {
                b.qs[v - 16] >> 4
            };
            (q as i32 - 8, f16_to_f32(b.d))
        }
        _ => (0, 0.0),
    }
}

/// Output columns `js` (see the module doc for the activation layout).
///
/// # Safety
/// As [`super::rows`].
pub(super) unsafe fn rows(job: &RowsJob<'_>) {
    let (w, m, n, bias, y) = (job.w, job.m, job.n, job.bias, job.y);
    let Some(layout) = ActLayout::for_weights(w) else {
        return;
    };
    let k = w.cols();
    let np = pairs(k);
    for r in 0..m {
        let qs = &job.qs[r * np * PAIR..];
        let sc = &job.scale[r * np * LANES..];
        for j in job.js.clone() {
            let mut acc = 0.0f32;
            for b in 0..k / QK {
                let (p, half) = (b / 2, b % 2);
                let mut isum = 0i32;
                let mut dw = 0.0;
                for v in 0..QK {
                    let pos = p * PAIR + pair_pos(layout, half * QK + v);
                    let (q, d) = weight(w, j, b * QK + v);
                    isum += q * qs[pos] as i32;
                    dw = d;
                }
                let dx = sc[(p * PAIR + pair_pos(layout, half * QK)) / 4];
                acc += dw * dx * isum as f32;
            }
            // SAFETY: the caller's promise (r < m, j < n).
            unsafe { *y.add(r * n + j) = acc + bias.map_or(0.0, |b| b[j]) };
        }
    }
}

/// The plain twin of [`super::quantize`].
pub fn quantize(
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) -> Result<(), KernelError> {
    check_quantize(x, m, k, out)?;
    quantize_rows(layout, x, m, k, out);
    Ok(())
}

pub(super) fn quantize_rows(
    layout: ActLayout,
    x: &[f32],
    m: usize,
    k: usize,
    out: &mut QuantizedActs<'_>,
) {
    let np = pairs(k);
    let off = layout.offset();
    for r in 0..m {
        let xr = &x[r * k..(r + 1) * k];
        let qs = &mut out.qs[r * np * PAIR..(r + 1) * np * PAIR];
        let corr = &mut out.corr[r * np * LANES..(r + 1) * np * LANES];
        let scale = &mut out.scale[r * np * LANES..(r + 1) * np * LANES];
        qs.fill(0);
        scale.fill(0.0);
        for (b, blk) in xr.chunks_exact(QK).enumerate() {
            let mut q = [0i8; QK];
            let d = quantize_block(blk, &mut q);
            let (p, half) = (b / 2, b % 2);
            for (v, &qv) in q.iter().enumerate() {
                let pos = p * PAIR + pair_pos(layout, half * QK + v);
                qs[pos] = qv;
                scale[pos / 4] = d;
            }
        }
        for (c, q4) in corr.iter_mut().zip(qs.chunks_exact(4)) {
            *c = -off * q4.iter().map(|&q| q as i32).sum::<i32>();
        }
    }
}

/// One block's values `round(x / d)` (ties to even) into `q`, and its scale
/// `d = max|x| / 127` (0 for an all-zero block).
pub(super) fn quantize_block(x: &[f32], q: &mut [i8]) -> f32 {
    let amax = x.iter().fold(0.0f32, |a, v| a.max(v.abs()));
    let d = amax / 127.0;
    let id = if d > 0.0 { 1.0 / d } else { 0.0 };
    for (o, &v) in q.iter_mut().zip(x) {
        *o = (v * id).round_ties_even().clamp(-127.0, 127.0) as i8;
    }
    d
}

/// The whole product on this thread.
pub fn matmul(
    w: &Matrix<'_>,
    acts: &QuantizedActs<'_>,
    m: usize,
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check_acts(w, acts, m, bias, y)?;
    // SAFETY: y is m × n (checked) and this thread writes all of it.
    let job = RowsJob {
        w,
        js: 0..w.rows(),
        qs: acts.qs,
        corr: acts.corr,
        scale: acts.scale,
        m,
        bias,
        y: y.as_mut_ptr(),
        n: w.rows(),
    };
    unsafe { rows(&job) };
    Ok(())
}
