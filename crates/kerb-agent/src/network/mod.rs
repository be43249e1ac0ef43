//! The paper's Q-network (Table 2) on candle, with hand-written forward and backward passes.
//!
//! Conv 6@7×7 stride 3 → ReLU → MaxPool 2 → Conv 12@4×4 → ReLU → MaxPool 2 → Dense 216 ReLU →
//! Dense 12. Candle's own conv/pool autograd is slow here and wrong in places (max-pool grads
//! scaled by 1/4, conv backward failing on some non-square inputs, an input gradient always
//! computed for layer 1), so the network has no autograd graph at all. Both convolutions are
//! computed directly, tap by tap into vector accumulators (`kernels`: for these few filters far
//! faster than patches + matmul); pooling is a plain loop that remembers its argmax; the dense
//! layers and their gradients are candle matmuls. The backward pass is written out: exact
//! max-pool gradients, no input gradient for layer 1, and both conv weight gradients read only
//! the positions that won their pooling window (a quarter of them, fewer after the ReLU mask).
//!
//! Two rewrites keep the arithmetic equal to ReLU-then-pool while doing less work: the max is
//! taken before the bias and ReLU (both are monotone and the bias is per channel), and the
//! pooled maps are written channel-first so the flatten order is PyTorch's (c, h, w).
//!
//! Parameters use PyTorch layouts and stable names ([`PARAM_NAMES`]); see `docs/CHECKPOINTS.md`.

mod kernels;
#[cfg(test)]
mod tests;

use candle_core::{Device, Tensor};
use kerb_env::{PAPER_ACTION_COUNT, Pcg64, simd_fast};
use kernels::{
    Dims, PhasedInput, VECTOR, channel_sums, column_sums, conv1_direct, conv1_weight_grad,
    conv2_backward, conv2_direct, dense, matrix, pool_planar_bias_relu, relu_grad,
    relu_grad_in_place, scale_bytes, to_vec, with_both,
};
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

/// The Q-network: parameter values plus candle tensors of the same values for the dense
/// layers' matmuls.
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

    /// Moves every parameter a fraction `tau` of the way to `other`'s (a Polyak target step),
    /// parameter by parameter in f32.
    pub fn polyak_toward(&mut self, other: &QNetwork, tau: f32) -> Result<()> {
        self.update(|values| {
            for (mine, theirs) in values.iter_mut().zip(&other.values) {
                mine.iter_mut()
                    .zip(theirs)
                    .for_each(|(m, t)| *m += tau * (t - *m));
            }
        })
    }

    /// Q-values of a batch of `u8` states (each `state_len` bytes), row-major (batch, 12).
    pub fn q_values(&self, states: &[u8], batch: usize) -> Result<Vec<f32>> {
        Ok(self.forward(states, batch)?.0)
    }

    /// Q-values plus what the backward pass needs.
    pub fn forward(&self, states: &[u8], batch: usize) -> Result<(Vec<f32>, ForwardCache)> {
        let input = self.input_values(states, batch)?;
        let phased = simd_fast(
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
        let phased = simd_fast(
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
        simd_fast(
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
        let (pooled1, arg1) = simd_fast(
            #[inline(always)]
            || pool_planar_bias_relu(conv1, conv1_dims, first, &self.values[1]),
        );

        let (mut pooled1, arg1) = (pooled1, arg1);
        // Zeros after the last row, for conv2's full-register reads.
        pooled1.extend([0.0; VECTOR]);
        let conv2 = conv2_direct(&pooled1, g, batch, &self.values[2]);
        let conv2_dims = Dims::new(batch, CONV2_FILTERS, g.conv2);
        let (flat, arg2) = simd_fast(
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
        let (dw_conv2, mut d_pooled1) = simd_fast(
            #[inline(always)]
            || conv2_backward(g, &cache.tail, &self.values[2], &d_flat),
        );
        let pool1_dims = Dims::new(batch, CONV1_FILTERS, g.pool1);
        relu_grad_in_place(&mut d_pooled1, &cache.tail.pooled1);
        let d_conv1_bias = channel_sums(&d_pooled1, pool1_dims);
        let dw_conv1 = simd_fast(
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
