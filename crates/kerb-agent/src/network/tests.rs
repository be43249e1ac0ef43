//! The network against an independent reference: the same layers written with candle's
//! autograd ops, forward values and every gradient compared, on odd sizes too.

use super::kernels::{PhasedInput, conv_direct_portable, conv1_direct, conv1_source, for_each_tap};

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
        .map(|(v, s)| Var::from_tensor(&Tensor::from_slice(v, s, &Device::Cpu).unwrap()).unwrap())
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
    // The portable loop against the definition, and the dispatched kernel (AVX-512 where the
    // CPU has it) against the portable loop, to the bit: every CPU must train the same run.
    // On a width that needs two column blocks and on stacked channels.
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
            assert_eq!(got.to_bits(), want.to_bits(), "output {i}: {got} vs {want}");
        }
        let dispatched = conv1_direct::<12>(&phased, &kernels);
        let differing = dispatched
            .iter()
            .zip(&portable)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differing, 0, "dispatched kernel against the portable loop");
    }
}
