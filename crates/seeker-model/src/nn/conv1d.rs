//! The U-Net's temporal convolutions and group norm, channels last (`[B, T, C]`), as one
//! matrix product over batch × time.
//!
//! burn `flex` convolves each sample on its own: with DP's short horizons (16, 8, 4 steps)
//! every GEMM has 4–16 rows and runs in gemm's narrowest microkernel, which took 64 % of a
//! training step of the paper-size head. Here the taps are gathered for the whole batch
//! (`[B·T_out, C_in·K]`, im2col) and multiplied once with the `[C_in·K, C_out]` weight, as
//! PyTorch's oneDNN does; autodiff goes through the same matmul, so the backward pass gets
//! large GEMMs too. The parameters stay burn's `Conv1d` / `ConvTranspose1d` modules (same
//! records, same initialisation); only their forward is replaced. Activations stay channels
//! last through the whole U-Net, so the gathered taps are already the GEMM's row layout and no
//! step transposes an activation (burn's strided element-wise path was 15 % of a step).

use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{GroupNorm, PaddingConfig1d};
use burn::prelude::*;
use burn::tensor::ops::PadMode;
use burn::tensor::s;

/// `conv.forward(x)` for groups = 1, dilation = 1, channels last: x `[B, T, C_in]` →
/// `[B, T_out, C_out]`, `T_out = (T + 2p − K) / stride + 1`.
pub fn conv1d(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    debug_assert!(
        conv.groups == 1 && conv.dilation == 1,
        "grouped/dilated conv"
    );
    let w = conv.weight.val();
    let [cout, cin, k] = w.dims();
    let [b, t, _] = x.dims();
    let (left, right) = match &conv.padding {
        PaddingConfig1d::Explicit(l, r) => (*l, *r),
        PaddingConfig1d::Same => ((k - 1) / 2, k - 1 - (k - 1) / 2),
        PaddingConfig1d::Valid => (0, 0),
    };
    let stride = conv.stride;
    let t_out = (t + left + right - k) / stride + 1;
    let cols = if k == 1 && stride == 1 && left + right == 0 {
        x.reshape([b * t, cin])
    } else {
        let xp = if left + right > 0 {
            x.pad([(0, 0), (left, right), (0, 0)], PadMode::Constant(0.0))
        } else {
            x
        };
        // Tap j of output step u reads input step u·stride + j.
        let taps: Vec<Tensor<3>> = (0..k)
            .map(|j| {
                let end = j + (t_out - 1) * stride + 1;
                if stride == 1 {
                    xp.clone().slice(s![.., j..end, ..])
                } else {
                    xp.clone().slice(s![.., j..end;stride, ..])
                }
            })
            .collect();
        // [B, T_out, C_in, K] → [B·T_out, C_in·K]
        Tensor::stack::<4>(taps, 3).reshape([b * t_out, cin * k])
    };
    let mut y = cols.matmul(w.reshape([cout, cin * k]).transpose());
    if let Some(bias) = &conv.bias {
        y = y + bias.val().reshape([1, cout]);
    }
    y.reshape([b, t_out, cout])
}

/// `up.forward(x)` for groups = 1, dilation = 1, channels last: x `[B, T, C_in]` →
/// `[B, (T − 1)·stride − 2p + K + p_out, C_out]`. Each input step's `[C_out, K]` product is
/// laid down at `i·stride + j` and summed (overlap-add), then `p` is cropped off each end.
pub fn conv_transpose1d(up: &ConvTranspose1d, x: Tensor<3>) -> Tensor<3> {
    debug_assert!(up.groups == 1 && up.dilation == 1, "grouped/dilated conv");
    let w = up.weight.val();
    let [cin, cout, k] = w.dims();
    let [b, t, _] = x.dims();
    let stride = up.stride;
    // [B·T, C_in] × [C_in, C_out·K] → [B, T, C_out, K]
    let z = x
        .reshape([b * t, cin])
        .matmul(w.reshape([cin, cout * k]))
        .reshape([b, t, cout, k]);
    let full = (t - 1) * stride + k;
    let spread_len = (t - 1) * stride + 1;
    let mut sum: Option<Tensor<3>> = None;
    for j in 0..k {
        // tap j of every step: [B, T, C_out], spread to stride (zeros between), shifted by j
        let tap = z
            .clone()
            .slice(s![.., .., .., j..j + 1])
            .reshape([b, t, cout]);
        let spread = if stride == 1 {
            tap
        } else {
            let mut parts = vec![tap.clone()];
            parts.extend((1..stride).map(|_| tap.zeros_like()));
            Tensor::stack::<4>(parts, 2)
                .reshape([b, t * stride, cout])
                .slice(s![.., 0..spread_len, ..])
        };
        let placed = spread.pad(
            [(0, 0), (j, full - j - spread_len), (0, 0)],
            PadMode::Constant(0.0),
        );
        sum = Some(match sum {
            Some(acc) => acc + placed,
            None => placed,
        });
    }
    let mut y = sum.expect("kernel size is at least 1");
    let p = up.padding;
    let t_out = full - 2 * p + up.padding_out;
    if up.padding_out > 0 {
        y = y.pad(
            [(0, 0), (0, up.padding_out), (0, 0)],
            PadMode::Constant(0.0),
        );
    }
    y = y.slice(s![.., p..p + t_out, ..]);
    if let Some(bias) = &up.bias {
        y = y + bias.val().reshape([1, 1, cout]);
    }
    y
}

/// `norm.forward(x)` channels last: x `[B, T, C]` → `[B, T, C]`, statistics over the time
/// steps and the channels of each group (biased variance, as burn's and PyTorch's).
pub fn group_norm(norm: &GroupNorm, x: Tensor<3>) -> Tensor<3> {
    let [b, t, c] = x.dims();
    let g = norm.num_groups;
    let x = x.reshape([b, t, g, c / g]);
    let mean = x.clone().mean_dim(3).mean_dim(1); // [B, 1, G, 1]
    let centred = x - mean;
    let var = centred.clone().square().mean_dim(3).mean_dim(1);
    let y = (centred / (var + norm.epsilon).sqrt()).reshape([b, t, c]);
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) if norm.affine => {
            y * gamma.val().reshape([1, 1, c]) + beta.val().reshape([1, 1, c])
        }
        _ => y,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::tensor::Distribution;

    /// Largest `|x − y| / (1 + |y|)` between two tensors' values.
    fn worst<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
        let a: Vec<f32> = a.into_data().try_to_vec().unwrap();
        let b: Vec<f32> = b.into_data().try_to_vec().unwrap();
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
            .fold(0.0f32, f32::max)
    }

    fn close(a: Tensor<3>, b: Tensor<3>, what: &str) {
        assert_eq!(a.dims(), b.dims(), "{what}");
        let worst = worst(a, b);
        assert!(worst < 1e-4, "{what}: differs from burn's by {worst}");
    }

    fn grads_close<const D: usize>(
        a: &Tensor<D>,
        b: &Tensor<D>,
        ga: &burn::tensor::Gradients,
        gb: &burn::tensor::Gradients,
        what: &str,
    ) {
        let worst = worst(a.grad(ga).unwrap(), b.grad(gb).unwrap());
        assert!(worst < 1e-4, "{what} gradient differs by {worst}");
    }

    #[test]
    fn convolutions_and_group_norm_match_burns_forward_and_backward() {
        let _rng = crate::device::rng_lock();
        let device = Device::flex().autodiff();
        device.seed(3);
        // The U-Net's shapes: k 5 same, k 3 stride 2 (down), k 1 (residual, output).
        let cases = [
            (6, 10, 5, 1, 2, 8),
            (8, 8, 3, 2, 1, 8),
            (5, 3, 1, 1, 0, 7),
            (4, 6, 3, 2, 1, 7),
        ];
        for (cin, cout, k, stride, p, t) in cases {
            let conv = Conv1dConfig::new(cin, cout, k)
                .with_stride(stride)
                .with_padding(PaddingConfig1d::Explicit(p, p))
                .init(&device);
            let x = Tensor::<3>::random([3, cin, t], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let x2 = x.clone().detach().require_grad();
            let ours = conv1d(&conv, x.clone().swap_dims(1, 2)).swap_dims(1, 2);
            let theirs = conv.forward(x2.clone());
            let what = format!("conv k {k} stride {stride} pad {p}");
            close(ours.clone().inner(), theirs.clone().inner(), &what);
            let probe = Tensor::<3>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (theirs * probe).sum().backward();
            grads_close(&x, &x2, &ga, &gb, &format!("{what} input"));
            grads_close(
                &conv.weight.val(),
                &conv.weight.val(),
                &ga,
                &gb,
                &format!("{what} weight"),
            );
        }
        for (cin, cout, t) in [(6, 4, 4), (3, 5, 8)] {
            let up = ConvTranspose1dConfig::new([cin, cout], 4)
                .with_stride(2)
                .with_padding(1)
                .init(&device);
            let x = Tensor::<3>::random([2, cin, t], Distribution::Normal(0.0, 1.0), &device)
                .require_grad();
            let x2 = x.clone().detach().require_grad();
            let ours = conv_transpose1d(&up, x.clone().swap_dims(1, 2)).swap_dims(1, 2);
            let theirs = up.forward(x2.clone());
            close(ours.clone().inner(), theirs.clone().inner(), "transpose");
            let probe = Tensor::<3>::random(ours.dims(), Distribution::Normal(0.0, 1.0), &device);
            let ga = (ours * probe.clone()).sum().backward();
            let gb = (theirs * probe).sum().backward();
            grads_close(&x, &x2, &ga, &gb, "transpose input");
            grads_close(
                &up.weight.val(),
                &up.weight.val(),
                &ga,
                &gb,
                "transpose weight",
            );
        }
    }
}
