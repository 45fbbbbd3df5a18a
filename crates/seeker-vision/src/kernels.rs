//! Numeric kernels for inference: GEMM-backed linear layers, LayerNorm, exact GELU,
//! softmax attention and the convolutions EfficientNet needs.
//!
//! Matrix products go through the `gemm` crate (runtime-dispatched AVX-512/AVX2/FMA
//! kernels, the GEMM candle uses). The element-wise loops are compiled three times
//! (AVX-512, AVX2+FMA, baseline) and chosen once at run time, so one portable binary
//! vectorises on whatever CPU runs it. All buffers are row-major `f32`.

use rayon::prelude::*;

// ---------------------------------------------------------------------------
// Threads

/// Number of threads the kernels use (the rayon pool's size).
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// Set the size of the global thread pool once, before any kernel runs. Later calls
/// are ignored (rayon's global pool cannot be resized).
pub fn init_threads(n: usize) {
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(n.max(1))
        .build_global();
}

fn parallelism(flops: usize) -> gemm::Parallelism {
    let n = threads();
    if n > 1 && flops >= 1 << 20 {
        gemm::Parallelism::Rayon(n)
    } else {
        gemm::Parallelism::None
    }
}

// ---------------------------------------------------------------------------
// Matrix products

/// A strided matrix view: element `(r, c)` is at `ptr[r * rs + c * cs]`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        View {
            data,
            rs: cols,
            cs: 1,
        }
    }
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst[m, n] (row stride dst_rs) = (accumulate ? dst : 0) + a[m, k] · b[k, n]`.
///
/// Panics if a view does not cover its shape: callers pass buffers they allocated
/// from the same shapes, never outside data.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    a: View<'_>,
    b: View<'_>,
    m: usize,
    k: usize,
    n: usize,
    accumulate: bool,
    parallel: bool,
) {
    assert!(
        a.fits(m, k) && b.fits(k, n),
        "matmul operand smaller than its shape"
    );
    assert!(
        m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst.len(),
        "matmul destination too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    let par = if parallel {
        parallelism(m * n * k)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above bound every index the strided views can touch.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// `y[rows, n] = x[rows, k] · w[k, n] + bias[n]`, in parallel; `n = bias.len()`.
fn affine_into(y: &mut [f32], x: &[f32], rows: usize, w: &[f32], bias: &[f32], k: usize) {
    let n = bias.len();
    for row in y.chunks_exact_mut(n) {
        row.copy_from_slice(bias);
    }
    matmul(
        y,
        n,
        View::rows(x, k),
        View::rows(w, n),
        rows,
        k,
        n,
        true,
        true,
    );
}

/// A frozen fully connected layer `y = x Wᵀ + b`, stored as `Wᵀ` (`[in, out]`).
pub struct Linear {
    w_t: Vec<f32>,
    bias: Vec<f32>,
    pub din: usize,
    pub dout: usize,
}

impl Linear {
    /// From PyTorch's layout: `weight [out, in]`, `bias [out]` (zeros when absent).
    pub fn from_torch(weight: &[f32], bias: Option<Vec<f32>>, dout: usize, din: usize) -> Self {
        assert_eq!(weight.len(), dout * din, "linear weight size");
        let mut w_t = vec![0.0; din * dout];
        for o in 0..dout {
            for i in 0..din {
                w_t[i * dout + o] = weight[o * din + i];
            }
        }
        let bias = bias.unwrap_or_else(|| vec![0.0; dout]);
        assert_eq!(bias.len(), dout, "linear bias size");
        Linear {
            w_t,
            bias,
            din,
            dout,
        }
    }

    /// The weight transposed, `[in, out]` row-major: `y = x · W + b`.
    pub fn weight_t(&self) -> &[f32] {
        &self.w_t
    }

    /// `[out]` (zeros for a layer without bias).
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// Stack several layers that read the same input into one (`[q; k; v]`).
    pub fn concat(parts: &[Linear]) -> Self {
        let din = parts[0].din;
        let dout: usize = parts.iter().map(|p| p.dout).sum();
        let mut w_t = vec![0.0; din * dout];
        let mut bias = Vec::with_capacity(dout);
        let mut col = 0;
        for p in parts {
            assert_eq!(p.din, din, "concatenated layers must share their input");
            for i in 0..din {
                w_t[i * dout + col..i * dout + col + p.dout]
                    .copy_from_slice(&p.w_t[i * p.dout..(i + 1) * p.dout]);
            }
            bias.extend_from_slice(&p.bias);
            col += p.dout;
        }
        Linear {
            w_t,
            bias,
            din,
            dout,
        }
    }

    /// x: `[rows, in]` → `[rows, out]`.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y = vec![0.0; rows * self.dout];
        self.forward_into(x, rows, &mut y);
        y
    }

    /// x: `[rows, in]` → y: `[rows, out]` (overwritten).
    pub fn forward_into(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        assert_eq!(x.len(), rows * self.din, "linear input size");
        affine_into(y, x, rows, &self.w_t, &self.bias, self.din);
    }
}

// ---------------------------------------------------------------------------
// Element-wise functions, vectorisable (no branches, no libm calls)

/// `exp(x)` to about 2 ulp (Cephes `expf`), for `x` in the f32 range; saturates outside.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.336_55, 88.376_26);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let r2 = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r2 + r + 1.0;
    let bits = ((n as i32 + 127) as u32) << 23;
    y * f32::from_bits(bits)
}

/// `erf(x)`, Abramowitz & Stegun 7.1.26 (absolute error ≤ 1.5e-7).
#[inline(always)]
pub fn erf_f32(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t
        + 0.254_829_6)
        * t;
    let y = 1.0 - poly * exp_f32(-a * a);
    y.copysign(x)
}

/// The exact (erf) GELU, as `nn.GELU()` and HF's `"gelu"`.
#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $body
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the features this copy was compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body
        }
    };
}

multiversion! {
    /// In place: `x = gelu(x)`.
    fn gelu_chunk(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu_f32(*v);
        }
    }
}

multiversion! {
    /// In place: `row = softmax(row · scale)` (`scale > 0`). Sixteen partial maxima and
    /// sums so the reductions vectorise.
    fn softmax_chunk(row: &mut [f32], scale: f32) {
        let mut lanes = [f32::NEG_INFINITY; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (l, v) in lanes.iter_mut().zip(c) {
                *l = l.max(*v);
            }
        }
        let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for v in chunks.remainder() {
            max = max.max(*v);
        }
        let shift = max * scale;
        let mut sums = [0.0f32; 16];
        let mut chunks = row.chunks_exact_mut(16);
        for c in &mut chunks {
            for (s, v) in sums.iter_mut().zip(c.iter_mut()) {
                *v = exp_f32(*v * scale - shift);
                *s += *v;
            }
        }
        let mut sum: f32 = sums.iter().sum();
        for v in chunks.into_remainder() {
            *v = exp_f32(*v * scale - shift);
            sum += *v;
        }
        let inv = 1.0 / sum;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

/// In place exact GELU over a buffer, in parallel.
pub fn gelu_inplace(x: &mut [f32]) {
    x.par_chunks_mut(16 * 1024).for_each(gelu_chunk);
}

/// In place `min(max(x, 0), 6)`.
pub fn relu6_inplace(x: &mut [f32]) {
    x.par_chunks_mut(16 * 1024).for_each(|c| {
        for v in c {
            *v = v.clamp(0.0, 6.0);
        }
    });
}

/// Softmax of one row after scaling by `scale` (> 0).
pub fn softmax_row(row: &mut [f32], scale: f32) {
    softmax_chunk(row, scale);
}

/// LayerNorm over the last dimension: x `[rows, d]` → out `[rows, d]`.
pub fn layer_norm(x: &[f32], d: usize, gamma: &[f32], beta: &[f32], eps: f32, out: &mut [f32]) {
    assert_eq!(x.len(), out.len(), "layer_norm buffers");
    out.par_chunks_mut(d)
        .zip(x.par_chunks(d))
        .for_each(|(o, r)| {
            let mean = r.iter().sum::<f32>() / d as f32;
            let var = r.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for i in 0..d {
                o[i] = (r[i] - mean) * inv * gamma[i] + beta[i];
            }
        });
}

/// A frozen LayerNorm's parameters.
pub struct LayerNorm {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub eps: f32,
}

impl LayerNorm {
    /// x `[rows, d]` → `[rows, d]`.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; x.len()];
        layer_norm(
            x,
            self.gamma.len(),
            &self.gamma,
            &self.beta,
            self.eps,
            &mut out,
        );
        out
    }
}

// ---------------------------------------------------------------------------
// Attention

/// Multi-head self-attention core on a fused projection.
///
/// qkv: `[batch * n, 3 * heads * hd]` (q, k, v side by side, head-major inside each) →
/// out: `[batch * n, heads * hd]`, softmax(q kᵀ / √hd + mask) v per head.
/// `key_mask`, when given, is `[batch, n]` additive (0 or −∞-like) over keys.
pub fn attention(
    qkv: &[f32],
    batch: usize,
    n: usize,
    heads: usize,
    hd: usize,
    key_mask: Option<&[f32]>,
    out: &mut [f32],
) {
    let d = heads * hd;
    assert_eq!(qkv.len(), batch * n * 3 * d, "attention qkv size");
    assert_eq!(out.len(), batch * n * d, "attention output size");
    let scale = 1.0 / (hd as f32).sqrt();
    // One task per (sample, head); each writes a disjoint column block of `out`.
    let out_ptr = SendPtr(out.as_mut_ptr());
    (0..batch * heads).into_par_iter().for_each_init(
        || vec![0.0f32; n * n],
        |scores, task| {
            let (b, h) = (task / heads, task % heads);
            let base = b * n * 3 * d;
            let q = &qkv[base + h * hd..];
            let k = &qkv[base + d + h * hd..];
            let v = &qkv[base + 2 * d + h * hd..];
            matmul(
                scores,
                n,
                View {
                    data: q,
                    rs: 3 * d,
                    cs: 1,
                },
                View {
                    data: k,
                    rs: 1,
                    cs: 3 * d,
                },
                n,
                hd,
                n,
                false,
                false,
            );
            for row in scores.chunks_exact_mut(n) {
                if let Some(mask) = key_mask {
                    let m = &mask[b * n..(b + 1) * n];
                    for (s, mv) in row.iter_mut().zip(m) {
                        *s = *s * scale + mv;
                    }
                    softmax_row(row, 1.0);
                } else {
                    softmax_row(row, scale);
                }
            }
            // SAFETY: task (b, h) writes rows b*n..(b+1)*n, columns h*hd..(h+1)*hd only;
            // no two tasks share an element, and `out` outlives the parallel loop.
            let dst = unsafe {
                std::slice::from_raw_parts_mut(
                    out_ptr.get().add(b * n * d + h * hd),
                    (n - 1) * d + hd,
                )
            };
            matmul(
                dst,
                d,
                View {
                    data: scores,
                    rs: n,
                    cs: 1,
                },
                View {
                    data: v,
                    rs: 3 * d,
                    cs: 1,
                },
                n,
                n,
                hd,
                false,
                false,
            );
        },
    );
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only for the disjoint writes documented in `attention`.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

// ---------------------------------------------------------------------------
// Convolutions (NHWC), TensorFlow "SAME" padding

/// Output size and leading pad of TF "SAME" padding along one axis.
pub fn same_padding(input: usize, kernel: usize, stride: usize) -> (usize, usize) {
    let out = input.div_ceil(stride);
    let total = ((out - 1) * stride + kernel).saturating_sub(input);
    (out, total / 2)
}

/// A frozen convolution with BatchNorm folded in, weights as `[kh*kw*cin, cout]`.
pub struct Conv2d {
    w: Vec<f32>,
    bias: Vec<f32>,
    pub k: usize,
    pub stride: usize,
    pub cin: usize,
    pub cout: usize,
    pub depthwise: bool,
}

/// Folded BatchNorm: `y = x * scale + shift` per channel.
pub struct BatchNorm {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl BatchNorm {
    pub fn new(gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32], eps: f32) -> Self {
        let scale: Vec<f32> = gamma
            .iter()
            .zip(var)
            .map(|(g, v)| g / (v + eps).sqrt())
            .collect();
        let shift = beta
            .iter()
            .zip(mean)
            .zip(&scale)
            .map(|((b, m), s)| b - m * s)
            .collect();
        BatchNorm { scale, shift }
    }
}

impl Conv2d {
    /// From PyTorch's `[cout, cin/groups, k, k]` weight (no bias) and the BatchNorm after it.
    pub fn from_torch(
        weight: &[f32],
        cout: usize,
        cin: usize,
        k: usize,
        stride: usize,
        depthwise: bool,
        bn: &BatchNorm,
    ) -> Self {
        let per = if depthwise { 1 } else { cin };
        assert_eq!(weight.len(), cout * per * k * k, "conv weight size");
        let mut w = vec![0.0; k * k * per * cout];
        for o in 0..cout {
            for i in 0..per {
                for y in 0..k {
                    for x in 0..k {
                        let src = ((o * per + i) * k + y) * k + x;
                        let dst = ((y * k + x) * per + i) * cout + o;
                        w[dst] = weight[src] * bn.scale[o];
                    }
                }
            }
        }
        Conv2d {
            w,
            bias: bn.shift.clone(),
            k,
            stride,
            cin,
            cout,
            depthwise,
        }
    }

    /// x: `[batch, h, w, cin]` → (`[batch, oh, ow, cout]`, oh, ow).
    pub fn forward(&self, x: &[f32], batch: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        assert_eq!(x.len(), batch * h * w * self.cin, "conv input size");
        let (oh, pad_t) = same_padding(h, self.k, self.stride);
        let (ow, pad_l) = same_padding(w, self.k, self.stride);
        let mut y = vec![0.0; batch * oh * ow * self.cout];
        if self.depthwise {
            self.depthwise_into(x, h, w, oh, ow, pad_t, pad_l, &mut y);
        } else if self.k == 1 && self.stride == 1 {
            affine_into(&mut y, x, batch * h * w, &self.w, &self.bias, self.cin);
        } else {
            let kk = self.k * self.k * self.cin;
            let mut cols = vec![0.0; batch * oh * ow * kk];
            cols.par_chunks_mut(oh * ow * kk)
                .enumerate()
                .for_each(|(b, img_cols)| {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            let row = &mut img_cols[(oy * ow + ox) * kk..(oy * ow + ox + 1) * kk];
                            for ky in 0..self.k {
                                let iy = (oy * self.stride + ky) as isize - pad_t as isize;
                                for kx in 0..self.k {
                                    let ix = (ox * self.stride + kx) as isize - pad_l as isize;
                                    let dst = &mut row[(ky * self.k + kx) * self.cin
                                        ..(ky * self.k + kx + 1) * self.cin];
                                    if iy >= 0 && (iy as usize) < h && ix >= 0 && (ix as usize) < w
                                    {
                                        let src =
                                            ((b * h + iy as usize) * w + ix as usize) * self.cin;
                                        dst.copy_from_slice(&x[src..src + self.cin]);
                                    }
                                }
                            }
                        }
                    }
                });
            affine_into(&mut y, &cols, batch * oh * ow, &self.w, &self.bias, kk);
        }
        (y, oh, ow)
    }

    #[allow(clippy::too_many_arguments)]
    fn depthwise_into(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        oh: usize,
        ow: usize,
        pad_t: usize,
        pad_l: usize,
        y: &mut [f32],
    ) {
        let c = self.cout;
        y.par_chunks_mut(ow * c)
            .enumerate()
            .for_each(|(row_index, out_row)| {
                let (b, oy) = (row_index / oh, row_index % oh);
                for ox in 0..ow {
                    let acc = &mut out_row[ox * c..(ox + 1) * c];
                    acc.copy_from_slice(&self.bias);
                    for ky in 0..self.k {
                        let iy = (oy * self.stride + ky) as isize - pad_t as isize;
                        if iy < 0 || iy as usize >= h {
                            continue;
                        }
                        for kx in 0..self.k {
                            let ix = (ox * self.stride + kx) as isize - pad_l as isize;
                            if ix < 0 || ix as usize >= w {
                                continue;
                            }
                            let src = &x[((b * h + iy as usize) * w + ix as usize) * c..][..c];
                            let wk = &self.w[(ky * self.k + kx) * c..][..c];
                            for ((a, s), k) in acc.iter_mut().zip(src).zip(wk) {
                                *a += s * k;
                            }
                        }
                    }
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_erf_match_std_and_reference_values() {
        for i in -2000..2000 {
            let x = i as f32 * 0.04;
            let e = exp_f32(x);
            let r = (x as f64).exp();
            assert!(
                ((e as f64 - r) / r).abs() < 3e-7,
                "exp({x}) = {e}, expected {r}"
            );
        }
        // erf reference values (Abramowitz & Stegun table 7.1)
        for (x, r) in [
            (0.0f32, 0.0f64),
            (0.5, 0.520_499_877_8),
            (1.0, 0.842_700_792_9),
            (2.0, 0.995_322_265_0),
            (-1.5, -0.966_105_146_5),
        ] {
            assert!((erf_f32(x) as f64 - r).abs() < 3e-7, "erf({x})");
        }
        assert!((gelu_f32(1.0) - 0.841_344_7).abs() < 1e-6);
        assert!((gelu_f32(-3.0) - -0.004_049_67).abs() < 1e-6);
    }

    #[test]
    fn linear_matches_a_naive_product() {
        let (dout, din, rows) = (5, 7, 3);
        let w: Vec<f32> = (0..dout * din).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..dout).map(|i| i as f32 * 0.1).collect();
        let x: Vec<f32> = (0..rows * din).map(|i| (i as f32 * 0.11).cos()).collect();
        let y = Linear::from_torch(&w, Some(b.clone()), dout, din).forward(&x, rows);
        for r in 0..rows {
            for o in 0..dout {
                let want: f32 = (0..din)
                    .map(|i| x[r * din + i] * w[o * din + i])
                    .sum::<f32>()
                    + b[o];
                assert!((y[r * dout + o] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn softmax_rows_sum_to_one_and_keep_order() {
        let mut row = vec![1.0, 2.0, 3.0, -50.0];
        softmax_row(&mut row, 1.0);
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let e: Vec<f64> = [1.0f64, 2.0, 3.0, -50.0].iter().map(|v| v.exp()).collect();
        let s: f64 = e.iter().sum();
        for (a, b) in row.iter().zip(&e) {
            assert!((*a as f64 - b / s).abs() < 1e-6);
        }
    }

    #[test]
    fn same_padding_is_tensorflows() {
        assert_eq!(same_padding(224, 3, 2), (112, 0)); // total 1: nothing before, one after
        assert_eq!(same_padding(112, 3, 1), (112, 1));
        assert_eq!(same_padding(28, 5, 2), (14, 1)); // total 3: one before, two after
    }
}
