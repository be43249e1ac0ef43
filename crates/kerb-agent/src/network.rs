//! The paper's Q-network (Table 2) on candle, with hand-written forward and backward passes.
//!
//! Conv 6@7×7 stride 3 → ReLU → MaxPool 2 → Conv 12@4×4 → ReLU → MaxPool 2 → Dense 216 ReLU →
//! Dense 12. Candle's own conv/pool autograd is slow here and wrong in places (max-pool grads
//! scaled by 1/4, conv backward failing on some non-square inputs, an input gradient always
//! computed for layer 1), so each conv is an im2col followed by a candle matmul, pooling is a
//! plain loop that remembers its argmax, and the backward pass is written out with matmuls:
//! exact max-pool gradients, no input gradient for layer 1, no autograd graph at all. Layer 1's
//! weight gradient reads only the patches that won their pooling window, from the input itself.
//!
//! Two rewrites keep the arithmetic equal to ReLU-then-pool while doing less work: the max is
//! taken before the bias and ReLU (both are monotone and the bias is per channel), and the
//! pooled maps are written channel-first so the flatten order is PyTorch's (c, h, w).
//!
//! Parameters use PyTorch layouts and stable names ([`PARAM_NAMES`]); see `docs/CHECKPOINTS.md`.

use candle_core::{CpuStorage, Device, Storage, Tensor};
use kerb_env::PAPER_ACTION_COUNT;
use kerb_env::rng::Pcg64;
use kerb_env::simd;
use thiserror::Error;

/// Network outputs: one Q-value per paper action.
pub const N_ACTIONS: usize = PAPER_ACTION_COUNT;
const CONV1_FILTERS: usize = 6;
const CONV1_KERNEL: usize = 7;
const CONV1_STRIDE: usize = 3;
const CONV2_FILTERS: usize = 12;
const CONV2_KERNEL: usize = 4;
const POOL: usize = 2;
const HIDDEN: usize = 216;
/// Zeros after the scaled input, so that a kernel row can be read as 8 lanes (one past its 7
/// taps) even at the very end of the batch.
const INPUT_PAD: usize = 8;
/// Output columns the direct layer-1 convolution computes together (two AVX-512 registers
/// per filter; the 30 columns of a 96-wide input fit in one block).
const CONV1_LANES: usize = 32;

/// Parameter names, in the order every parameter list in this module uses.
pub const PARAM_NAMES: [&str; 8] = [
    "conv1.weight",
    "conv1.bias",
    "conv2.weight",
    "conv2.bias",
    "fc1.weight",
    "fc1.bias",
    "fc2.weight",
    "fc2.bias",
];

/// Errors of the network.
#[derive(Debug, Error)]
pub enum NetworkError {
    /// The input is too small to leave at least one value after the second pooling.
    #[error("input {channels}×{height}×{width} is too small for the network")]
    InputTooSmall {
        /// Channels.
        channels: usize,
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// A batch of states has the wrong number of bytes.
    #[error("expected {expected} input bytes for a batch of {batch}, got {got}")]
    InputSize {
        /// Bytes expected.
        expected: usize,
        /// Bytes given.
        got: usize,
        /// Batch size.
        batch: usize,
    },
    /// A parameter has the wrong number of values.
    #[error("parameter `{name}` has shape {got:?}, expected {expected:?}")]
    ParamShape {
        /// Parameter name.
        name: &'static str,
        /// Shape given.
        got: Vec<usize>,
        /// Shape expected.
        expected: Vec<usize>,
    },
    /// A parameter list does not have one entry per [`PARAM_NAMES`] name.
    #[error("expected 8 parameters, got {0}")]
    ParamCount(usize),
    /// Two networks that must share an input layout do not.
    #[error("the two networks have different input geometries or scales")]
    Mismatch,
    /// A candle operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A tensor was not contiguous f32 CPU storage.
    #[error("tensor is not contiguous f32 on the CPU")]
    Storage,
}

type Result<T> = std::result::Result<T, NetworkError>;

/// Every layer's spatial size for one input shape (Keras 'valid' convs, floor pooling).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Input channels (stacked frames).
    pub channels: usize,
    /// Input rows.
    pub height: usize,
    /// Input columns.
    pub width: usize,
    /// Conv 1 output (rows, cols).
    pub conv1: (usize, usize),
    /// Pool 1 output.
    pub pool1: (usize, usize),
    /// Conv 2 output.
    pub conv2: (usize, usize),
    /// Pool 2 output.
    pub pool2: (usize, usize),
}

fn valid(size: usize, kernel: usize, stride: usize) -> usize {
    if size < kernel {
        0
    } else {
        (size - kernel) / stride + 1
    }
}

impl Geometry {
    /// The sizes for a (channels, height, width) input.
    pub fn new(channels: usize, height: usize, width: usize) -> Result<Self> {
        let conv1 = (
            valid(height, CONV1_KERNEL, CONV1_STRIDE),
            valid(width, CONV1_KERNEL, CONV1_STRIDE),
        );
        let pool1 = (conv1.0 / POOL, conv1.1 / POOL);
        let conv2 = (
            valid(pool1.0, CONV2_KERNEL, 1),
            valid(pool1.1, CONV2_KERNEL, 1),
        );
        let pool2 = (conv2.0 / POOL, conv2.1 / POOL);
        if channels == 0 || pool2.0 == 0 || pool2.1 == 0 {
            return Err(NetworkError::InputTooSmall {
                channels,
                height,
                width,
            });
        }
        Ok(Geometry {
            channels,
            height,
            width,
            conv1,
            pool1,
            conv2,
            pool2,
        })
    }

    /// Bytes of one input state.
    pub fn state_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// Width of the flattened second pooling (the first dense layer's input).
    pub fn flat_len(&self) -> usize {
        CONV2_FILTERS * self.pool2.0 * self.pool2.1
    }

    /// Shapes of the parameters, in [`PARAM_NAMES`] order.
    pub fn param_shapes(&self) -> [Vec<usize>; 8] {
        [
            vec![CONV1_FILTERS, self.channels, CONV1_KERNEL, CONV1_KERNEL],
            vec![CONV1_FILTERS],
            vec![CONV2_FILTERS, CONV1_FILTERS, CONV2_KERNEL, CONV2_KERNEL],
            vec![CONV2_FILTERS],
            vec![HIDDEN, self.flat_len()],
            vec![HIDDEN],
            vec![N_ACTIONS, HIDDEN],
            vec![N_ACTIONS],
        ]
    }

    /// Glorot fan-in and fan-out of each weight (Keras: receptive field × channels for convs).
    fn fans(&self, index: usize) -> (usize, usize) {
        let shape = &self.param_shapes()[index];
        let receptive: usize = shape[2..].iter().product();
        (shape[1] * receptive, shape[0] * receptive)
    }
}

/// What the forward pass keeps for the backward pass.
pub struct ForwardCache {
    batch: usize,
    /// The scaled input (plus [`INPUT_PAD`] zeros): layer 1's weight gradient reads its
    /// patches straight from here instead of from a cached im2col of the whole batch.
    input: Vec<f32>,
    tail: Tail,
}

/// The cached activations after the first convolution.
struct Tail {
    arg1: Vec<u8>,
    /// Channel-first, followed by 16 zeros.
    pooled1: Vec<f32>,
    arg2: Vec<u8>,
    flat: Tensor,
    hidden: Tensor,
}

/// The Q-network: parameter values plus candle tensors of the same values for the matmuls.
#[derive(Clone, Debug)]
pub struct QNetwork {
    geometry: Geometry,
    /// The f32 input scale, widened: each byte is scaled in f64 and rounded once to f32.
    input_scale: f64,
    values: Vec<Vec<f32>>,
    tensors: Vec<Tensor>,
}

impl QNetwork {
    /// Keras-default initialisation: Glorot-uniform weights, zero biases, drawn from `rng` in
    /// [`PARAM_NAMES`] order.
    pub fn glorot(geometry: Geometry, input_scale: f32, rng: &mut Pcg64) -> Result<Self> {
        let shapes = geometry.param_shapes();
        let values = shapes
            .iter()
            .enumerate()
            .map(|(i, shape)| {
                let len = shape.iter().product();
                if shape.len() == 1 {
                    return vec![0.0; len];
                }
                let (fan_in, fan_out) = geometry.fans(i);
                let limit = (6.0 / (fan_in + fan_out) as f64).sqrt();
                (0..len)
                    .map(|_| rng.uniform(-limit, limit) as f32)
                    .collect()
            })
            .collect();
        Self::from_values(geometry, input_scale, values)
    }

    /// A network from parameter values in [`PARAM_NAMES`] order, each flattened row-major.
    pub fn from_values(
        geometry: Geometry,
        input_scale: f32,
        values: Vec<Vec<f32>>,
    ) -> Result<Self> {
        let shapes = geometry.param_shapes();
        if values.len() != shapes.len() {
            return Err(NetworkError::ParamCount(values.len()));
        }
        for ((name, shape), v) in PARAM_NAMES.iter().zip(&shapes).zip(&values) {
            if v.len() != shape.iter().product::<usize>() {
                return Err(NetworkError::ParamShape {
                    name,
                    got: vec![v.len()],
                    expected: shape.clone(),
                });
            }
        }
        let mut net = QNetwork {
            geometry,
            input_scale: f64::from(input_scale),
            values,
            tensors: Vec::new(),
        };
        net.rebuild_tensors()?;
        Ok(net)
    }

    fn rebuild_tensors(&mut self) -> Result<()> {
        let shapes = self.geometry.param_shapes();
        self.tensors = self
            .values
            .iter()
            .zip(shapes)
            .map(|(v, shape)| Tensor::from_slice(v, shape, &Device::Cpu))
            .collect::<candle_core::Result<_>>()?;
        Ok(())
    }

    /// The input and layer sizes.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// Parameter values in [`PARAM_NAMES`] order.
    pub fn values(&self) -> &[Vec<f32>] {
        &self.values
    }

    /// Changes the parameters in place (e.g. an optimizer step), then refreshes the tensors.
    pub fn update(&mut self, f: impl FnOnce(&mut [Vec<f32>])) -> Result<()> {
        f(&mut self.values);
        self.rebuild_tensors()
    }

    /// Makes this network's parameters equal to `other`'s (a hard target sync).
    pub fn copy_from(&mut self, other: &QNetwork) {
        self.values.clone_from(&other.values);
        // Tensors are immutable and reference counted, so sharing them is a copy.
        self.tensors.clone_from(&other.tensors);
    }

    /// Q-values of a batch of `u8` states (each `state_len` bytes), row-major (batch, 12).
    pub fn q_values(&self, states: &[u8], batch: usize) -> Result<Vec<f32>> {
        Ok(self.forward(states, batch)?.0)
    }

    /// Q-values plus what the backward pass needs.
    pub fn forward(&self, states: &[u8], batch: usize) -> Result<(Vec<f32>, ForwardCache)> {
        let input = self.input_values(states, batch)?;
        let phased = simd::fast(
            #[inline(always)]
            || PhasedInput::new(&input, &self.geometry, batch),
        );
        let conv1 = conv1_direct::<CONV1_FILTERS>(&phased, &self.values[0]);
        let (q, tail) = self.after_conv1(&conv1, 0, CONV1_FILTERS, batch)?;
        Ok((q, ForwardCache { batch, input, tail }))
    }

    /// Q-values of the same states under two networks of one geometry (online and target on
    /// s′): the input is prepared once and both first convolutions run as one pass over it
    /// with the two kernel sets stacked.
    pub fn q_values_pair(
        first: &QNetwork,
        second: &QNetwork,
        states: &[u8],
        batch: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        if first.geometry != second.geometry || first.input_scale != second.input_scale {
            return Err(NetworkError::Mismatch);
        }
        let input = first.input_values(states, batch)?;
        let phased = simd::fast(
            #[inline(always)]
            || PhasedInput::new(&input, &first.geometry, batch),
        );
        let kernels = [first.values[0].as_slice(), &second.values[0]].concat();
        let conv1 = conv1_direct::<{ 2 * CONV1_FILTERS }>(&phased, &kernels);
        let maps = 2 * CONV1_FILTERS;
        let (a, _) = first.after_conv1(&conv1, 0, maps, batch)?;
        let (b, _) = second.after_conv1(&conv1, CONV1_FILTERS, maps, batch)?;
        Ok((a, b))
    }

    /// The batch scaled to f32, channel-first, followed by [`INPUT_PAD`] zeros.
    fn input_values(&self, states: &[u8], batch: usize) -> Result<Vec<f32>> {
        let expected = batch * self.geometry.state_len();
        if states.len() != expected || batch == 0 {
            return Err(NetworkError::InputSize {
                expected,
                got: states.len(),
                batch,
            });
        }
        // Converting once and copying whole kernel rows is cheaper than converting each of the
        // ~5 overlapping copies im2col makes of every pixel.
        let mut input = Vec::with_capacity(expected + INPUT_PAD);
        simd::fast(
            #[inline(always)]
            || scale_bytes(states, self.input_scale, &mut input),
        );
        input.extend([0.0; INPUT_PAD]);
        Ok(input)
    }

    /// Every layer after the first convolution, whose output `conv1` is channel-first
    /// (batch, `maps`, y, x) with this network's filters at maps `first..first + 6`.
    fn after_conv1(
        &self,
        conv1: &[f32],
        first: usize,
        maps: usize,
        batch: usize,
    ) -> Result<(Vec<f32>, Tail)> {
        let g = &self.geometry;
        let conv1_dims = Dims::new(batch, maps, g.conv1);
        let (pooled1, arg1) = simd::fast(
            #[inline(always)]
            || pool_planar_bias_relu(conv1, conv1_dims, first, &self.values[1]),
        );

        let (mut pooled1, arg1) = (pooled1, arg1);
        // Zeros after the last row, for conv2's full-register reads.
        pooled1.extend([0.0; VECTOR]);
        let conv2 = conv2_direct(&pooled1, g, batch, &self.values[2]);
        let conv2_dims = Dims::new(batch, CONV2_FILTERS, g.conv2);
        let (flat, arg2) = simd::fast(
            #[inline(always)]
            || pool_planar_bias_relu(&conv2, conv2_dims, 0, &self.values[3]),
        );

        let flat = matrix(flat, g.flat_len())?;
        let hidden = dense(&flat, &self.tensors[4], &self.values[5], true)?;
        let hidden = matrix(hidden, HIDDEN)?;
        let q = dense(&hidden, &self.tensors[6], &self.values[7], false)?;
        let tail = Tail {
            arg1,
            pooled1,
            arg2,
            flat,
            hidden,
        };
        Ok((q, tail))
    }

    /// Gradients of a loss with respect to every parameter, given dLoss/dQ (batch, 12) and the
    /// cache of the forward pass that produced Q. Returned in [`PARAM_NAMES`] order.
    pub fn backward(&self, cache: &ForwardCache, dq: &[f32]) -> Result<Vec<Vec<f32>>> {
        let g = &self.geometry;
        let batch = cache.batch;
        if dq.len() != batch * N_ACTIONS {
            return Err(NetworkError::InputSize {
                expected: batch * N_ACTIONS,
                got: dq.len(),
                batch,
            });
        }
        let d_fc2 = column_sums(dq, N_ACTIONS);
        let dq_t = matrix(dq.to_vec(), N_ACTIONS)?;
        let dw_fc2 = dq_t.t()?.matmul(&cache.tail.hidden)?;

        let d_hidden = dq_t.matmul(&self.tensors[6])?;
        let d_hidden = with_both(&d_hidden, &cache.tail.hidden, relu_grad)?;
        let d_fc1 = column_sums(&d_hidden, HIDDEN);
        let d_hidden = matrix(d_hidden, HIDDEN)?;
        let dw_fc1 = d_hidden.t()?.matmul(&cache.tail.flat)?;

        let d_flat = d_hidden.matmul(&self.tensors[4])?;
        let d_flat = with_both(&d_flat, &cache.tail.flat, relu_grad)?;
        let pool2_dims = Dims::new(batch, CONV2_FILTERS, g.pool2);
        let d_conv2_bias = channel_sums(&d_flat, pool2_dims);
        let (dw_conv2, mut d_pooled1) = simd::fast(
            #[inline(always)]
            || conv2_backward(g, &cache.tail, &self.values[2], &d_flat),
        );
        let pool1_dims = Dims::new(batch, CONV1_FILTERS, g.pool1);
        relu_grad_in_place(&mut d_pooled1, &cache.tail.pooled1);
        let d_conv1_bias = channel_sums(&d_pooled1, pool1_dims);
        let dw_conv1 = simd::fast(
            #[inline(always)]
            || conv1_weight_grad(g, &cache.input, &d_pooled1, &cache.tail.arg1),
        );

        Ok(vec![
            dw_conv1,
            d_conv1_bias,
            dw_conv2,
            d_conv2_bias,
            to_vec(&dw_fc1)?,
            d_fc1,
            to_vec(&dw_fc2)?,
            d_fc2,
        ])
    }
}

/// (batch, channels, rows, cols) of an activation map.
#[derive(Clone, Copy, Debug)]
struct Dims {
    batch: usize,
    channels: usize,
    h: usize,
    w: usize,
}

impl Dims {
    fn new(batch: usize, channels: usize, (h, w): (usize, usize)) -> Self {
        Dims {
            batch,
            channels,
            h,
            w,
        }
    }
}

fn matrix(data: Vec<f32>, cols: usize) -> Result<Tensor> {
    let rows = data.len() / cols.max(1);
    Ok(Tensor::from_vec(data, (rows, cols), &Device::Cpu)?)
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    with_slice(t, <[f32]>::to_vec)
}

/// Runs `f` on a contiguous f32 CPU tensor's data without copying it.
fn with_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets().ok_or(NetworkError::Storage)?;
    match &*storage {
        Storage::Cpu(CpuStorage::F32(data)) => Ok(f(&data[start..end])),
        _ => Err(NetworkError::Storage),
    }
}

fn with_both(grad: &Tensor, out: &Tensor, f: fn(&[f32], &[f32]) -> Vec<f32>) -> Result<Vec<f32>> {
    with_slice(grad, |g| with_slice(out, |o| f(g, o)))?
}

/// Appends each byte times `scale`, rounded to f32. Computed rather than looked up in a table
/// of the 256 values (the same numbers) because a conversion vectorises and a lookup does not.
#[inline(always)]
fn scale_bytes(bytes: &[u8], scale: f64, out: &mut Vec<f32>) {
    out.extend(bytes.iter().map(|&v| (f64::from(v) * scale) as f32));
}

/// Layer 1's input rearranged so that its stride-3 convolution reads contiguous runs: each
/// input row is split into three phase rows holding columns 3j, 3j + 1 and 3j + 2. The tap at
/// kernel column kx = 3q + p of output column x then sits at index x + q of phase row p, so
/// one output row is a sum of shifted phase rows times scalar weights.
struct PhasedInput {
    data: Vec<f32>,
    /// Floats per phase row: every block of [`CONV1_LANES`] outputs plus the two-column
    /// overhang of the last kernel columns, zero-filled past the real pixels.
    row_len: usize,
    batch: usize,
    geometry: Geometry,
}

impl PhasedInput {
    #[inline(always)]
    fn new(input: &[f32], g: &Geometry, batch: usize) -> Self {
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
const VECTOR: usize = 16;

/// The sizes of one direct convolution (no bias, 'valid').
#[derive(Clone, Copy, Debug)]
struct ConvShape {
    batch: usize,
    channels: usize,
    kernel: usize,
    /// Output (rows, cols).
    out: (usize, usize),
}

/// A valid convolution with `F` filters `kernels` (F, channels, k, k), computed directly:
/// per output row and block of `R`·16 columns, every filter keeps one accumulator per column
/// and each kernel tap adds a run of input values times the tap's weight to it.
/// `run(sample, channel, out_row, ky, kx, first_col)` gives the (at least `R`·16) input values
/// that tap multiplies for those output columns. Output channel-first (batch, F, y, x).
///
/// For these layers' handful of filters this is far faster than patches + matmul, whose
/// product is (positions × taps)·(taps × F) with F = 6 or 12. With AVX-512 the accumulators
/// live in registers and each tap is fused multiply-adds (so the results differ from the
/// portable loop in the last bits).
fn conv_direct<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
) -> Vec<f32> {
    let mut out = vec![0f32; shape.batch * F * shape.out.0 * shape.out.1];
    #[cfg(target_arch = "x86_64")]
    if simd::has_avx512() {
        // SAFETY: the CPU has AVX-512F, checked just above.
        unsafe { conv_direct_avx512::<F, R>(shape, kernels, &run, &mut out) };
        return out;
    }
    simd::fast(
        #[inline(always)]
        || conv_direct_portable::<F, R>(shape, kernels, &run, &mut out),
    );
    out
}

/// Calls `block(sample, output row, first column)` for every block of `R`·16 outputs and
/// stores the `F` accumulator rows it returns.
#[inline(always)]
fn for_output_blocks<const F: usize, const R: usize>(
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
fn for_each_tap(shape: ConvShape, mut visit: impl FnMut(usize, usize, usize, usize)) {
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
fn weights_by_tap<const F: usize>(kernels: &[f32]) -> Vec<[f32; F]> {
    let taps = kernels.len() / F;
    (0..taps)
        .map(|tap| std::array::from_fn(|f| kernels[f * taps + tap]))
        .collect()
}

/// [`conv_direct`] for any CPU.
#[inline(always)]
fn conv_direct_portable<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: &impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
    out: &mut [f32],
) {
    let by_tap = weights_by_tap::<F>(kernels);
    for_output_blocks::<F, R>(shape, out, |b, oy, x0| {
        let mut acc = [[[0f32; VECTOR]; R]; F];
        for_each_tap(shape, |c, ky, kx, tap| {
            let values = run(b, c, oy, ky, kx, x0);
            for (registers, &w) in acc.iter_mut().zip(&by_tap[tap]) {
                for (register, part) in registers.iter_mut().zip(values.chunks_exact(VECTOR)) {
                    if let Some(part) = part.as_array() {
                        *register = multiply_add(*register, w, part);
                    }
                }
            }
        });
        acc
    });
}

/// [`conv_direct`] with AVX-512: `R`·F accumulator registers (24 of the 32 for the paired
/// first layer), `R` input loads and F broadcast weights per tap.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn conv_direct_avx512<'a, const F: usize, const R: usize>(
    shape: ConvShape,
    kernels: &[f32],
    run: &impl Fn(usize, usize, usize, usize, usize, usize) -> &'a [f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::{
        __m512, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_setzero_ps,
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
                    *register = _mm512_fmadd_ps(w, part, *register);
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
fn conv1_direct<const F: usize>(input: &PhasedInput, kernels: &[f32]) -> Vec<f32> {
    let (shape, run) = conv1_source(input);
    conv_direct::<F, { CONV1_LANES / VECTOR }>(shape, kernels, run)
}

/// The shape of layer 1 and where each of its taps reads in the phase-split input.
#[allow(clippy::type_complexity)]
fn conv1_source<'a>(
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
fn conv2_direct(pooled1: &[f32], g: &Geometry, batch: usize, kernels: &[f32]) -> Vec<f32> {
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
fn pool_planar_bias_relu(conv: &[f32], d: Dims, first: usize, bias: &[f32]) -> (Vec<f32>, Vec<u8>) {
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
fn conv1_weight_grad(g: &Geometry, input: &[f32], d_pooled: &[f32], arg: &[u8]) -> Vec<f32> {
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
fn conv2_backward(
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
fn multiply_add<const N: usize>(mut acc: [f32; N], w: f32, x: &[f32; N]) -> [f32; N] {
    for (a, &v) in acc.iter_mut().zip(x) {
        *a += w * v;
    }
    acc
}

/// y = x·Wᵀ + b, optionally ReLU'd; `weight` is (out, in).
fn dense(x: &Tensor, weight: &Tensor, bias: &[f32], relu: bool) -> Result<Vec<f32>> {
    let y = x.matmul(&weight.t()?)?;
    with_slice(&y, |y| {
        y.chunks_exact(bias.len())
            .flat_map(|row| row.iter().zip(bias).map(|(v, b)| v + b))
            .map(|v| if relu { v.max(0.0) } else { v })
            .collect()
    })
}

fn relu_grad(grad: &[f32], out: &[f32]) -> Vec<f32> {
    grad.iter()
        .zip(out)
        .map(|(&g, &o)| if o > 0.0 { g } else { 0.0 })
        .collect()
}

fn relu_grad_in_place(grad: &mut [f32], out: &[f32]) {
    for (g, &o) in grad.iter_mut().zip(out) {
        if o <= 0.0 {
            *g = 0.0;
        }
    }
}

fn column_sums(m: &[f32], cols: usize) -> Vec<f32> {
    let mut out = vec![0f32; cols];
    for row in m.chunks_exact(cols) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
    out
}

/// Per-channel sums of a channel-first map.
fn channel_sums(m: &[f32], d: Dims) -> Vec<f32> {
    let mut out = vec![0f32; d.channels];
    for (i, plane) in m.chunks_exact(d.h * d.w).enumerate() {
        out[i % d.channels] += plane.iter().sum::<f32>();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn seeded(geometry: Geometry, seed: u64) -> QNetwork {
        QNetwork::glorot(geometry, 1.0 / 255.0, &mut Pcg64::from_seed(seed)).unwrap()
    }

    fn random_states(g: &Geometry, batch: usize, rng: &mut Pcg64) -> Vec<u8> {
        (0..batch * g.state_len())
            .map(|_| rng.below(256) as u8)
            .collect()
    }

    #[test]
    fn geometry_matches_the_paper_and_keras_floor_pooling() {
        let seed = Geometry::new(1, 96, 96).unwrap();
        assert_eq!(
            (seed.conv1, seed.pool1, seed.conv2, seed.pool2),
            ((30, 30), (15, 15), (12, 12), (6, 6))
        );
        assert_eq!(seed.flat_len(), 432);
        assert_eq!(Geometry::new(3, 84, 96).unwrap().flat_len(), 360);
        let paper = Geometry::new(1, 81, 96).unwrap();
        assert_eq!(
            (paper.conv1, paper.pool1, paper.conv2, paper.pool2),
            ((25, 30), (12, 15), (9, 12), (4, 6))
        );
        let params: usize = seed
            .param_shapes()
            .iter()
            .map(|s| s.iter().product::<usize>())
            .sum();
        assert_eq!(params, 97_596);
        assert!(Geometry::new(1, 20, 96).is_err());
    }

    #[test]
    fn glorot_init_is_seeded_and_bounded() {
        let g = Geometry::new(1, 96, 96).unwrap();
        let a = seeded(g, 3);
        assert_eq!(a.values(), seeded(g, 3).values());
        assert_ne!(a.values(), seeded(g, 4).values());
        let limit = (6.0f64 / (49.0 + 6.0 * 49.0)).sqrt() as f32;
        assert!(a.values()[0].iter().all(|w| w.abs() <= limit));
        assert!(a.values()[1].iter().all(|&b| b == 0.0));
    }

    /// The same network written with candle's autograd ops, as an independent reference. The
    /// pooling uses the reshape-max form (exact gradients), after cropping odd sizes.
    fn candle_reference(
        net: &QNetwork,
        states: &[u8],
        batch: usize,
        upstream: &[f32],
    ) -> (Vec<f32>, Vec<Vec<f32>>) {
        let g = net.geometry();
        let x: Vec<f32> = states.iter().map(|&v| v as f32 / 255.0).collect();
        let x = Tensor::from_vec(x, (batch, g.channels, g.height, g.width), &Device::Cpu).unwrap();
        let vars: Vec<Var> = net
            .values()
            .iter()
            .zip(g.param_shapes())
            .map(|(v, s)| {
                Var::from_tensor(&Tensor::from_slice(v, s, &Device::Cpu).unwrap()).unwrap()
            })
            .collect();
        let pool = |t: Tensor| {
            let (b, c, h, w) = t.dims4().unwrap();
            let t = t
                .narrow(2, 0, h / 2 * 2)
                .unwrap()
                .narrow(3, 0, w / 2 * 2)
                .unwrap();
            t.reshape((b, c, h / 2, 2, w / 2, 2))
                .unwrap()
                .max(5)
                .unwrap()
                .max(3)
                .unwrap()
        };
        let bias4 = |v: &Var| v.as_tensor().reshape((1, (), 1, 1)).unwrap();
        let c1 = x
            .conv2d(vars[0].as_tensor(), 0, 3, 1, 1)
            .unwrap()
            .broadcast_add(&bias4(&vars[1]))
            .unwrap();
        let p1 = pool(c1.relu().unwrap());
        let c2 = p1
            .conv2d(vars[2].as_tensor(), 0, 1, 1, 1)
            .unwrap()
            .broadcast_add(&bias4(&vars[3]))
            .unwrap();
        let p2 = pool(c2.relu().unwrap()).flatten_from(1).unwrap();
        let h = p2
            .matmul(&vars[4].as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(vars[5].as_tensor())
            .unwrap()
            .relu()
            .unwrap();
        let q = h
            .matmul(&vars[6].as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(vars[7].as_tensor())
            .unwrap();
        let up = Tensor::from_slice(upstream, (batch, N_ACTIONS), &Device::Cpu).unwrap();
        let loss = (&q * &up).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let gs = vars
            .iter()
            .map(|v| {
                grads
                    .get(v)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect();
        (q.flatten_all().unwrap().to_vec1().unwrap(), gs)
    }

    fn assert_close(name: &str, ours: &[f32], reference: &[f32]) {
        assert_eq!(ours.len(), reference.len(), "{name}");
        let scale = reference.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (a, b)) in ours.iter().zip(reference).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * scale,
                "{name}[{i}]: ours {a} vs candle {b}"
            );
        }
    }

    fn check_against_candle(channels: usize, height: usize, width: usize, batch: usize) {
        let g = Geometry::new(channels, height, width).unwrap();
        let mut rng = Pcg64::from_seed(11);
        // Non-zero biases so that the ReLU masks are exercised on both sides of zero.
        let mut net = seeded(g, 5);
        net.update(|v| {
            for i in [1, 3, 5, 7] {
                v[i].iter_mut()
                    .for_each(|b| *b = rng.uniform(-0.1, 0.1) as f32);
            }
        })
        .unwrap();
        let states = random_states(&g, batch, &mut rng);
        let upstream: Vec<f32> = (0..batch * N_ACTIONS)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let (q, cache) = net.forward(&states, batch).unwrap();
        let grads = net.backward(&cache, &upstream).unwrap();
        let (q_ref, grads_ref) = candle_reference(&net, &states, batch, &upstream);
        assert_close("q", &q, &q_ref);
        for (i, name) in PARAM_NAMES.iter().enumerate() {
            assert_close(name, &grads[i], &grads_ref[i]);
        }
    }

    #[test]
    fn forward_and_gradients_match_candle_autograd_on_odd_sizes() {
        // conv1 11×11 → pool 5×5 (odd row/col dropped) → conv2 2×2 → pool 1×1.
        check_against_candle(1, 37, 37, 3);
    }

    #[test]
    fn forward_and_gradients_match_candle_autograd_with_stacked_channels() {
        // Non-square, 2 channels: conv1 12×13 → pool 6×6 → conv2 3×3 → pool 1×1.
        check_against_candle(2, 40, 43, 2);
    }

    #[test]
    fn forward_and_gradients_match_candle_autograd_on_the_seed_input() {
        check_against_candle(1, 96, 96, 2);
    }

    #[test]
    fn paired_forward_equals_two_single_forwards() {
        let g = Geometry::new(3, 84, 96).unwrap();
        let (a, b) = (seeded(g, 1), seeded(g, 2));
        let states = random_states(&g, 4, &mut Pcg64::from_seed(5));
        let (qa, qb) = QNetwork::q_values_pair(&a, &b, &states, 4).unwrap();
        assert_close("first", &qa, &a.q_values(&states, 4).unwrap());
        assert_close("second", &qb, &b.q_values(&states, 4).unwrap());
    }

    #[test]
    fn batched_rows_equal_single_rows() {
        let g = Geometry::new(1, 81, 96).unwrap();
        let net = seeded(g, 2);
        let states = random_states(&g, 9, &mut Pcg64::from_seed(9));
        let batched = net.q_values(&states, 9).unwrap();
        for b in 0..9 {
            let one = net
                .q_values(&states[b * g.state_len()..(b + 1) * g.state_len()], 1)
                .unwrap();
            assert_close("row", &batched[b * 12..(b + 1) * 12], &one);
        }
        assert!(matches!(
            net.q_values(&states, 2),
            Err(NetworkError::InputSize { .. })
        ));
    }

    #[test]
    fn direct_convolution_paths_agree() {
        // The portable loop and (where the CPU has it) the AVX-512 kernel, against the
        // definition, on a width that needs two column blocks and on stacked channels.
        for (channels, height, width) in [(1, 96, 96), (3, 40, 110)] {
            let g = Geometry::new(channels, height, width).unwrap();
            let mut rng = Pcg64::from_seed(5);
            let input: Vec<f32> = (0..2 * g.state_len())
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect();
            let kernels: Vec<f32> = (0..12 * channels * 49)
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect();
            let phased = PhasedInput::new(&input, &g, 2);
            let (shape, run) = conv1_source(&phased);
            let mut portable = vec![0f32; 2 * 12 * g.conv1.0 * g.conv1.1];
            conv_direct_portable::<12, 2>(shape, &kernels, &run, &mut portable);
            let (oh, ow) = g.conv1;
            for (i, &got) in portable.iter().enumerate().step_by(37) {
                let (x, y, f, b) = (i % ow, i / ow % oh, i / (oh * ow) % 12, i / (12 * oh * ow));
                let mut want = 0f32;
                for_each_tap(shape, |c, ky, kx, tap| {
                    let pixel = ((b * channels + c) * height + 3 * y + ky) * width + 3 * x + kx;
                    want += kernels[f * channels * 49 + tap] * input[pixel];
                });
                assert!((got - want).abs() < 1e-4, "output {i}: {got} vs {want}");
            }
            assert_close(
                "dispatch",
                &conv1_direct::<12>(&phased, &kernels),
                &portable,
            );
        }
    }
}
