//! The layer kernels the network is built from: layer 1's input split into stride phases, the
//! direct convolutions (portable and AVX-512), max-pooling that keeps its argmax with bias and
//! ReLU after it, the hand-written backward passes, and the dense layers on candle's matmul.

use super::{
    CONV1_FILTERS, CONV1_KERNEL, CONV1_LANES, CONV1_STRIDE, CONV2_FILTERS, CONV2_KERNEL, Geometry,
    NetworkError, POOL, Result, Tail,
};
use candle_core::{CpuStorage, Device, Storage, Tensor};
use kerb_env::{has_avx512, simd_fast};

/// (batch, channels, rows, cols) of an activation map.
#[derive(Clone, Copy, Debug)]
pub(super) struct Dims {
    pub(super) batch: usize,
    pub(super) channels: usize,
    pub(super) h: usize,
    pub(super) w: usize,
}

impl Dims {
    pub(super) fn new(batch: usize, channels: usize, (h, w): (usize, usize)) -> Self {
        Dims {
            batch,
            channels,
            h,
            w,
        }
    }
}

pub(super) fn matrix(data: Vec<f32>, cols: usize) -> Result<Tensor> {
    let rows = data.len() / cols.max(1);
    Ok(Tensor::from_vec(data, (rows, cols), &Device::Cpu)?)
}

pub(super) fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    with_slice(t, <[f32]>::to_vec)
}

/// Runs `f` on a contiguous f32 CPU tensor's data without copying it.
pub(super) fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets().ok_or(NetworkError::Storage)?;
    match &*storage {
        Storage::Cpu(CpuStorage::F32(data)) => Ok(f(&data[start..end])),
        _ => Err(NetworkError::Storage),
    }
}

pub(super) fn with_both(
    grad: &Tensor,
    out: &Tensor,
    f: fn(&[f32], &[f32]) -> Vec<f32>,
) -> Result<Vec<f32>> {
    with_slice(grad, |g| with_slice(out, |o| f(g, o)))?
}

/// Appends each byte times `scale`, rounded to f32. Computed rather than looked up in a table
/// of the 256 values (the same numbers) because a conversion vectorises and a lookup does not.
#[inline(always)]
pub(super) fn scale_bytes(bytes: &[u8], scale: f64, out: &mut Vec<f32>) {
    out.extend(bytes.iter().map(|&v| (f64::from(v) * scale) as f32));
}

/// Layer 1's input rearranged so that its stride-3 convolution reads contiguous runs: each
/// input row is split into three phase rows holding columns 3j, 3j + 1 and 3j + 2. The tap at
/// kernel column kx = 3q + p of output column x then sits at index x + q of phase row p, so
/// one output row is a sum of shifted phase rows times scalar weights.
pub(super) struct PhasedInput {
    pub(super) data: Vec<f32>,
    /// Floats per phase row: every block of [`CONV1_LANES`] outputs plus the two-column
    /// overhang of the last kernel columns, zero-filled past the real pixels.
    pub(super) row_len: usize,
    pub(super) batch: usize,
    pub(super) geometry: Geometry,
}

impl PhasedInput {
    #[inline(always)]
    pub(super) fn new(input: &[f32], g: &Geometry, batch: usize) -> Self {
        let blocks = g.conv1.1.div_ceil(CONV1_LANES);
        let row_len = blocks * CONV1_LANES + (CONV1_KERNEL - 1) / CONV1_STRIDE;
        let rows = batch * g.channels * g.height;
        let mut data = vec![0f32; rows * CONV1_STRIDE * row_len];
        let source_rows = input.chunks_exact(g.width).take(rows);
        for (pixels, phases) in source_rows.zip(data.chunks_exact_mut(CONV1_STRIDE * row_len)) {
            let (first, rest) = phases.split_at_mut(row_len);
            let (second, third) = rest.split_at_mut(row_len);
            // Whole triples as one interleaved loop (which LLVM turns into vector shuffles),
            // then the one or two pixels of a width that is not a multiple of three.
            let (triples, tail) = pixels.as_chunks::<CONV1_STRIDE>();
            for (j, &[a, b, c]) in triples.iter().enumerate() {
                first[j] = a;
                second[j] = b;
                third[j] = c;
            }
            let j = triples.len();
            for (dst, &v) in [first, second].into_iter().zip(tail) {
                dst[j] = v;
            }
        }
        PhasedInput {
            data,
            row_len,
            batch,
            geometry: *g,
        }
    }

    /// The [`CONV1_LANES`] values of phase row `phase` of input row `row` (of channel
    /// `channel`, sample `sample`) starting at index `from`.
    #[inline(always)]
    fn run(&self, sample: usize, channel: usize, row: usize, phase: usize, from: usize) -> &[f32] {
        let g = &self.geometry;
        let phase_row = ((sample * g.channels + channel) * g.height + row) * CONV1_STRIDE + phase;
        let start = phase_row * self.row_len + from;
        &self.data[start..start + CONV1_LANES]
    }
}

/// Vector width, in floats, of the direct convolutions' accumulators (one AVX-512 register).
pub(super) const VECTOR: usize = 16;

/// The sizes of one direct convolution (no bias, 'valid').
#[derive(Clone, Copy, Debug)]
pub(super) struct ConvShape {
    pub(super) batch: usize,
    pub(super) channels: usize,
    pub(super) kernel: usize,
    /// Output (rows, cols).
    pub(super) out: (usize, usize),
}

/// A valid convolution with `F` filters `kernels` (F, channels, k, k), computed directly:
/// per output row and block of `R`·16 columns, every filter keeps one accumulator per column
/// and each kernel tap adds a run of input values times the tap's weight to it.
/// `run(sample, channel, out_row, ky, kx, first_col)` gives the (at least `R`·16) input values
/// that tap multiplies for those output columns. Output channel-first (batch, F, y, x).
///
/// For these layers' handful of filters this is far faster than patches + matmul, whose
/// product is (positions × taps)·(taps × F) with F = 6 or 12. With AVX-512 the accumulators
/// live in registers. Every path rounds the product and the sum apart, in the same tap order,
/// so every x86-64 CPU computes the same bits: a fused multiply-add would be faster on
/// AVX-512 but would make an AVX-512 machine train a different run from an AVX2 one, and a
/// run resumed on the other kind of machine differ from the uninterrupted run.
pub(super) fn conv_direct<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
) -> Vec<f32> {
    let mut out = vec![0f32; shape.batch * F * shape.out.0 * shape.out.1];
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU has AVX-512F, checked just above.
        unsafe { conv_direct_avx512::<F, R>(shape, kernels, &run, &mut out) };
        return out;
    }
    simd_fast(
        #[inline(always)]
        || conv_direct_portable::<F, R>(shape, kernels, &run, &mut out),
    );
    out
}

/// Calls `block(sample, output row, first column)` for every block of `R`·16 outputs and
/// stores the `F` accumulator rows it returns.
#[inline(always)]
pub(super) fn for_output_blocks<const F: usize, const R: usize>(
    shape: ConvShape,
    out: &mut [f32],
    mut block: impl FnMut(usize, usize, usize) -> [[[f32; VECTOR]; R]; F],
) {
    let (oh, ow) = shape.out;
    for b in 0..shape.batch {
        for oy in 0..oh {
            for x0 in (0..ow).step_by(R * VECTOR) {
                let acc = block(b, oy, x0);
                let width = (R * VECTOR).min(ow - x0);
                for (f, lanes) in acc.iter().enumerate() {
                    let at = ((b * F + f) * oh + oy) * ow + x0;
                    let lanes = lanes.as_flattened();
                    out[at..at + width].copy_from_slice(&lanes[..width]);
                }
            }
        }
    }
}

/// Calls `visit(channel, ky, kx, tap)` for the taps of a (channels, k, k) kernel in order,
/// `tap` being the index within one filter's kernel. Plain nested loops: a chain of
/// `flat_map`s here costs more than the multiply-adds it feeds.
#[inline(always)]
pub(super) fn for_each_tap(shape: ConvShape, mut visit: impl FnMut(usize, usize, usize, usize)) {
    let mut tap = 0;
    for c in 0..shape.channels {
        for ky in 0..shape.kernel {
            for kx in 0..shape.kernel {
                visit(c, ky, kx, tap);
                tap += 1;
            }
        }
    }
}

/// The weights of `F` filters (F, taps) regrouped tap-major, so that one tap's `F` weights are
/// one array.
pub(super) fn weights_by_tap<const F: usize>(kernels: &[f32]) -> Vec<[f32; F]> {
    let taps = kernels.len() / F;
    (0..taps)
        .map(|tap| std::array::from_fn(|f| kernels[f * taps + tap]))
        .collect()
}

/// [`conv_direct`] for any CPU.
#[inline(always)]
pub(super) fn conv_direct_portable<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: &impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
    out: &mut [f32],
) {
    let by_tap = weights_by_tap::<F>(kernels);
    // Both closures must be inlined into the caller's feature frame (`kerb_env::simd_fast`): compiled
    // as functions of their own they get the baseline SSE2 only (measured: 58 % of a
    // training run's time in them on an AVX2 machine).
    for_output_blocks::<F, R>(
        shape,
        out,
        #[inline(always)]
        |b, oy, x0| {
            let mut acc = [[[0f32; VECTOR]; R]; F];
            for_each_tap(
                shape,
                #[inline(always)]
                |c, ky, kx, tap| {
                    let values = run(b, c, oy, ky, kx, x0);
                    for (registers, &w) in acc.iter_mut().zip(&by_tap[tap]) {
                        for (register, part) in
                            registers.iter_mut().zip(values.chunks_exact(VECTOR))
                        {
                            if let Some(part) = part.as_array() {
                                *register = multiply_add(*register, w, part);
                            }
                        }
                    }
                },
            );
            acc
        },
    );
}

/// [`conv_direct`] with AVX-512: `R`·F accumulator registers (24 of the 32 for the paired
/// first layer), `R` input loads and F broadcast weights per tap; a multiply then an add per
/// accumulator, as [`multiply_add`] does (not `_mm512_fmadd_ps`: see [`conv_direct`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) fn conv_direct_avx512<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: &impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::{
        __m512, _mm512_add_ps, _mm512_loadu_ps, _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps,
        _mm512_storeu_ps,
    };
    let by_tap = weights_by_tap::<F>(kernels);
    for_output_blocks::<F, R>(shape, out, |b, oy, x0| {
        let mut acc: [[__m512; R]; F] = [[_mm512_setzero_ps(); R]; F];
        for_each_tap(shape, |c, ky, kx, tap| {
            let values = &run(b, c, oy, ky, kx, x0)[..R * VECTOR];
            // SAFETY: `values` holds R × 16 floats, checked by the slice just above.
            let parts: [__m512; R] = std::array::from_fn(|r| unsafe {
                _mm512_loadu_ps(values.as_ptr().add(r * VECTOR))
            });
            for (registers, &w) in acc.iter_mut().zip(&by_tap[tap]) {
                let w = _mm512_set1_ps(w);
                for (register, &part) in registers.iter_mut().zip(&parts) {
                    *register = _mm512_add_ps(*register, _mm512_mul_ps(w, part));
                }
            }
        });
        let mut lanes = [[[0f32; VECTOR]; R]; F];
        for (rows, registers) in lanes.iter_mut().zip(&acc) {
            for (row, &register) in rows.iter_mut().zip(registers) {
                // SAFETY: each row holds 16 floats.
                unsafe { _mm512_storeu_ps(row.as_mut_ptr(), register) };
            }
        }
        lanes
    });
}

/// Layer 1 (stride 3) over phase-split rows, `F` filters: two registers cover the 30 output
/// columns of a 96-wide input.
pub(super) fn conv1_direct<const F: usize>(input: &PhasedInput, kernels: &[f32]) -> Vec<f32> {
    let (shape, run) = conv1_source(input);
    conv_direct::<F, { CONV1_LANES / VECTOR }>(shape, kernels, run)
}

/// The shape of layer 1 and where each of its taps reads in the phase-split input.
#[allow(clippy::type_complexity)]
pub(super) fn conv1_source<'a>(
    input: &'a PhasedInput,
) -> (
    ConvShape,
    impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
) {
    let g = &input.geometry;
    let shape = ConvShape {
        batch: input.batch,
        channels: g.channels,
        kernel: CONV1_KERNEL,
        out: g.conv1,
    };
    let run = move |b, c, oy, ky, kx: usize, x0| {
        input.run(
            b,
            c,
            CONV1_STRIDE * oy + ky,
            kx % CONV1_STRIDE,
            x0 + kx / CONV1_STRIDE,
        )
    };
    (shape, run)
}

/// Layer 2 (stride 1) over the first pooled map (channel-first, followed by at least 16
/// zeros): one register covers the 12 output columns of a 96-wide input.
pub(super) fn conv2_direct(
    pooled1: &[f32],
    g: &Geometry,
    batch: usize,
    kernels: &[f32],
) -> Vec<f32> {
    let shape = ConvShape {
        batch,
        channels: CONV1_FILTERS,
        kernel: CONV2_KERNEL,
        out: g.conv2,
    };
    let (h, w) = g.pool1;
    conv_direct::<CONV2_FILTERS, 1>(shape, kernels, |b, c, oy, ky, kx, x0| {
        &pooled1[((b * CONV1_FILTERS + c) * h + oy + ky) * w + x0 + kx..]
    })
}

/// 2×2 max pooling (floor) of maps `first..first + bias.len()` of a channel-first conv output
/// (batch, d.channels, y, x), then bias and ReLU. Returns the channel-first pooled map and, per
/// pooled value, which of its window's four outputs (row-major, first maximum) won.
#[inline(always)]
pub(super) fn pool_planar_bias_relu(
    conv: &[f32],
    d: Dims,
    first: usize,
    bias: &[f32],
) -> (Vec<f32>, Vec<u8>) {
    let filters = bias.len();
    let (ph, pw) = (d.h / POOL, d.w / POOL);
    let plane = d.h * d.w;
    let mut out = vec![0f32; d.batch * filters * ph * pw];
    let mut arg = vec![0u8; out.len()];
    let mut o = 0;
    for b in 0..d.batch {
        for (c, &bias_c) in bias.iter().enumerate() {
            let map = &conv[(b * d.channels + first + c) * plane..][..plane];
            for py in 0..ph {
                let top = &map[POOL * py * d.w..][..POOL * d.w];
                let (upper, lower) = top.split_at(d.w);
                for px in 0..pw {
                    let x = POOL * px;
                    let window = [upper[x], upper[x + 1], lower[x], lower[x + 1]];
                    // Selects rather than branches, as in `pool_bias_relu`.
                    let (mut best, mut k) = (window[0], 0);
                    for (i, &v) in window.iter().enumerate().skip(1) {
                        let better = v > best;
                        best = if better { v } else { best };
                        k = if better { i } else { k };
                    }
                    out[o] = (best + bias_c).max(0.0);
                    arg[o] = k as u8;
                    o += 1;
                }
            }
        }
    }
    (out, arg)
}

/// Layer 1's weight gradient (filters, channels, 7, 7) from the pooled gradient alone: after
/// max-pooling only the winning conv output of each window gets a gradient, so only those
/// patches (a quarter, fewer after the ReLU mask) are read, straight from the input.
/// `arg` holds, per pooled value, the winner's place in its window as
/// [`pool_planar_bias_relu`] writes it. Each kernel row is accumulated as 8 lanes, the eighth
/// being discarded, so the inner loop is one vector multiply-add.
#[inline(always)]
pub(super) fn conv1_weight_grad(
    g: &Geometry,
    input: &[f32],
    d_pooled: &[f32],
    arg: &[u8],
) -> Vec<f32> {
    const LANES: usize = 8;
    let rows_per_filter = g.channels * CONV1_KERNEL;
    let mut acc = vec![[0f32; LANES]; CONV1_FILTERS * rows_per_filter];
    let (ph, pw) = g.pool1;
    let plane = g.height * g.width;
    let mut pooled = d_pooled.iter().zip(arg);
    for b in 0..d_pooled.len() / (CONV1_FILTERS * ph * pw) {
        for rows in acc.chunks_exact_mut(rows_per_filter) {
            for py in 0..ph {
                for px in 0..pw {
                    let Some((&grad, &k)) = pooled.next() else {
                        continue;
                    };
                    if grad == 0.0 {
                        continue;
                    }
                    let y = POOL * py + usize::from(k) / POOL;
                    let x = POOL * px + usize::from(k) % POOL;
                    let corner = b * g.state_len() + CONV1_STRIDE * (y * g.width + x);
                    for (r, lanes) in rows.iter_mut().enumerate() {
                        let (c, ky) = (r / CONV1_KERNEL, r % CONV1_KERNEL);
                        let start = corner + c * plane + ky * g.width;
                        // The eighth lane may run into the next row, sample or the padding.
                        let Some(pixels) = input
                            .get(start..start + LANES)
                            .and_then(|p| p.as_array::<LANES>())
                        else {
                            continue;
                        };
                        *lanes = multiply_add(*lanes, grad, pixels);
                    }
                }
            }
        }
    }
    acc.iter()
        .flat_map(|lanes| &lanes[..CONV1_KERNEL])
        .copied()
        .collect()
}

/// Layer 2's weight gradient (filters, 6, 4, 4) and its input's gradient (channel-first), from
/// the second pooling's gradient alone: only each window's winner carries a gradient, which
/// adds its input patch × gradient to its filter's weight gradient and its filter × gradient
/// to the input gradient. A quarter of the outputs (fewer after the ReLU mask), each 24 rows of
/// 4 taps, instead of two dense matmuls over every position.
#[inline(always)]
pub(super) fn conv2_backward(
    g: &Geometry,
    tail: &Tail,
    weights: &[f32],
    d_pooled2: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    const K: usize = CONV2_KERNEL;
    let rows_per_filter = CONV1_FILTERS * K;
    let (h, w) = g.pool1;
    let (ph, pw) = g.pool2;
    let batch = d_pooled2.len() / (CONV2_FILTERS * ph * pw);
    let mut dw = vec![[0f32; K]; CONV2_FILTERS * rows_per_filter];
    let mut d_input = vec![0f32; batch * CONV1_FILTERS * h * w];
    let (kernel_rows, _) = weights.as_chunks::<K>();
    let mut pooled = d_pooled2.iter().zip(&tail.arg2);
    for b in 0..batch {
        for (dw_rows, w_rows) in dw
            .chunks_exact_mut(rows_per_filter)
            .zip(kernel_rows.chunks_exact(rows_per_filter))
        {
            for py in 0..ph {
                for px in 0..pw {
                    let Some((&grad, &k)) = pooled.next() else {
                        continue;
                    };
                    if grad == 0.0 {
                        continue;
                    }
                    let y = POOL * py + usize::from(k) / POOL;
                    let x = POOL * px + usize::from(k) % POOL;
                    for (r, (dw_row, w_row)) in dw_rows.iter_mut().zip(w_rows).enumerate() {
                        let (c, ky) = (r / K, r % K);
                        let start = ((b * CONV1_FILTERS + c) * h + y + ky) * w + x;
                        let Some(patch) = tail
                            .pooled1
                            .get(start..start + K)
                            .and_then(|p| p.as_array())
                        else {
                            continue;
                        };
                        *dw_row = multiply_add(*dw_row, grad, patch);
                        if let Some(dst) = d_input
                            .get_mut(start..start + K)
                            .and_then(|d| d.as_mut_array::<K>())
                        {
                            *dst = multiply_add(*dst, grad, w_row);
                        }
                    }
                }
            }
        }
    }
    (dw.into_flattened(), d_input)
}

/// `acc + w · x` lane by lane, on values rather than through references, so that LLVM sees
/// no possible aliasing and emits one vector operation per step.
#[inline(always)]
pub(super) fn multiply_add<const N: usize>(mut acc: [f32; N], w: f32, x: &[f32; N]) -> [f32; N] {
    for (a, &v) in acc.iter_mut().zip(x) {
        *a += w * v;
    }
    acc
}

/// y = x·Wᵀ + b, optionally ReLU'd; `weight` is (out, in).
pub(super) fn dense(x: &Tensor, weight: &Tensor, bias: &[f32], relu: bool) -> Result<Vec<f32>> {
    let y = x.matmul(&weight.t()?)?;
    with_slice(&y, |y| {
        y.chunks_exact(bias.len())
            .flat_map(|row| row.iter().zip(bias).map(|(v, b)| v + b))
            .map(|v| if relu { v.max(0.0) } else { v })
            .collect()
    })
}

pub(super) fn relu_grad(grad: &[f32], out: &[f32]) -> Vec<f32> {
    grad.iter()
        .zip(out)
        .map(|(&g, &o)| if o > 0.0 { g } else { 0.0 })
        .collect()
}

pub(super) fn relu_grad_in_place(grad: &mut [f32], out: &[f32]) {
    for (g, &o) in grad.iter_mut().zip(out) {
        if o <= 0.0 {
            *g = 0.0;
        }
    }
}

pub(super) fn column_sums(m: &[f32], cols: usize) -> Vec<f32> {
    let mut out = vec![0f32; cols];
    for row in m.chunks_exact(cols) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
    out
}

/// Per-channel sums of a channel-first map.
pub(super) fn channel_sums(m: &[f32], d: Dims) -> Vec<f32> {
    let mut out = vec![0f32; d.channels];
    for (i, plane) in m.chunks_exact(d.h * d.w).enumerate() {
        out[i % d.channels] += plane.iter().sum::<f32>();
    }
    out
}
