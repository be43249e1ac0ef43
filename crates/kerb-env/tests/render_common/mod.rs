//! Scenes for the renderer's integration tests, built from Gymnasium's seed-0 track
//! (`tests/data/gym_track_seed0.csv`) with the tile and curb rules of spec §3.5–3.6,
//! so that the renderer can be tested before the env core steps a real car.

#![allow(dead_code)]

use std::path::PathBuf;

use kerb_env::{CarView, Colour, Pose, RoadPolygon, Scene};

// Gymnasium's `car_racing.py` values, written out here rather than taken from kerb-env, so
// that the scenes these tests draw follow the reference and not the code under test.
const SCALE: f64 = 6.0;
const CAR_SIZE: f64 = 0.02;
const TRACK_TURN_RATE: f64 = 0.31;
const TRACK_WIDTH: f64 = 40.0 / SCALE;
const BORDER: f64 = 8.0 / SCALE;
const BORDER_MIN_COUNT: usize = 4;
const TRACK_REWARD: f64 = 1000.0;
const WHEEL_POS: [[f64; 2]; 4] = [
    [-55.0 * CAR_SIZE, 80.0 * CAR_SIZE],
    [55.0 * CAR_SIZE, 80.0 * CAR_SIZE],
    [-55.0 * CAR_SIZE, -82.0 * CAR_SIZE],
    [55.0 * CAR_SIZE, -82.0 * CAR_SIZE],
];
const ROAD_COLOUR: Colour = [102.0, 102.0, 102.0];
const BACKGROUND_COLOUR: Colour = [102.0, 204.0, 102.0];
const GRASS_COLOUR: Colour = [102.0, 230.0, 102.0];
const CURB_WHITE: Colour = [255.0, 255.0, 255.0];
const CURB_RED: Colour = [255.0, 0.0, 0.0];

/// Where the golden data lives: inside the crate, so a fresh clone needs nothing else.
pub(crate) fn reference_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

/// One centre-line point of the reference track.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Point {
    pub beta: f64,
    pub x: f64,
    pub y: f64,
}

/// The seed-0 track points, in order.
pub(crate) fn seed0_track() -> Vec<Point> {
    let text = std::fs::read_to_string(reference_dir().join("gym_track_seed0.csv"))
        .expect("reference track CSV");
    text.lines()
        .skip(1)
        .map(|line| {
            let f: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
            Point {
                beta: f[2],
                x: f[3],
                y: f[4],
            }
        })
        .collect()
}

/// §3.5: which tiles get a curb (sustained turns, widened by the in-place backward pass).
fn curb_flags(points: &[Point]) -> Vec<bool> {
    let n = points.len();
    let beta = |i: isize| points[i.rem_euclid(n as isize) as usize].beta;
    let mut flags: Vec<bool> = (0..n as isize)
        .map(|i| {
            let mut good = true;
            let mut side = 0.0;
            for k in 0..BORDER_MIN_COUNT as isize {
                let d = beta(i - k) - beta(i - k - 1);
                good &= d.abs() > 0.2 * TRACK_TURN_RATE;
                side += d.signum();
            }
            good && side.abs() == BORDER_MIN_COUNT as f64
        })
        .collect();
    for i in 0..n {
        for k in 0..BORDER_MIN_COUNT {
            let j = (i + n - k) % n;
            flags[j] = flags[j] || flags[i];
        }
    }
    flags
}

/// The draw list of §3.6: tile i, then its curb if any. `visited` tiles show the base colour.
pub(crate) fn road(points: &[Point], visited: &[usize]) -> Vec<RoadPolygon> {
    let n = points.len();
    let flags = curb_flags(points);
    let mut list = Vec::new();
    for i in 0..n {
        let a = points[i];
        let b = points[(i + n - 1) % n];
        let (ra, rb) = ([a.beta.cos(), a.beta.sin()], [b.beta.cos(), b.beta.sin()]);
        let at = |p: Point, r: [f64; 2], d: f64| [p.x + d * r[0], p.y + d * r[1]];
        let w = TRACK_WIDTH;
        let stripe = (i % 3) as f64 * 2.55;
        let colour = if visited.contains(&i) {
            ROAD_COLOUR
        } else {
            ROAD_COLOUR.map(|c| c + stripe)
        };
        list.push(RoadPolygon::new(
            [at(a, ra, -w), at(a, ra, w), at(b, rb, w), at(b, rb, -w)],
            colour,
        ));
        if flags[i] {
            let side = (b.beta - a.beta).signum();
            let (inner, outer) = (side * w, side * (w + BORDER));
            list.push(RoadPolygon::new(
                [
                    at(a, ra, inner),
                    at(a, ra, outer),
                    at(b, rb, outer),
                    at(b, rb, inner),
                ],
                if i % 2 == 0 { CURB_WHITE } else { CURB_RED },
            ));
        }
    }
    list
}

/// A car at rest at (x, y) with hull angle `angle`: wheels at their anchors, straight.
pub(crate) fn car_at(x: f64, y: f64, angle: f64) -> CarView {
    let (sin, cos) = angle.sin_cos();
    let mut car = CarView {
        hull: Pose { x, y, angle },
        ..CarView::default()
    };
    for (wheel, [wx, wy]) in car.wheels.iter_mut().zip(WHEEL_POS) {
        wheel.pose = Pose {
            x: x + cos * wx - sin * wy,
            y: y + sin * wx + cos * wy,
            angle,
        };
    }
    car
}

/// Simulated time after `steps` agent steps past reset, accumulated as the env does.
pub(crate) fn time_after(steps: u32) -> f64 {
    (0..=steps).fold(0.0, |t, _| t + 0.02)
}

/// Hull angle of the reference car after 60 no-op steps on seed 0 (it settles from the
/// start heading −0.0890).
pub(crate) const SEED0_STEP60_ANGLE: f64 = -0.0847;

/// The seed-0 scene after 60 no-op steps: tiles 0 and 1 touched at reset, reward
/// 2·1000/N − 60·0.1 shown as "0000".
pub(crate) fn seed0_step60<'a>(road: &'a [RoadPolygon], points: &[Point]) -> Scene<'a> {
    Scene {
        road,
        background: BACKGROUND_COLOUR,
        grass: GRASS_COLOUR,
        car: car_at(points[0].x, points[0].y, SEED0_STEP60_ANGLE),
        time: time_after(60),
        score: 2.0 * TRACK_REWARD / points.len() as f64 - 6.0,
    }
}

/// The 96×96 reference observation from the `.npy` file (uint8, (96, 96, 3), C order).
pub(crate) fn reference_frame() -> Vec<u8> {
    let bytes = std::fs::read(reference_dir().join("gym_frame_seed0_step60.npy"))
        .expect("reference frame .npy");
    assert_eq!(&bytes[..6], b"\x93NUMPY", "not an .npy file");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(
        header.contains("'|u1'") && header.contains("(96, 96, 3)"),
        "{header}"
    );
    bytes[10 + header_len..].to_vec()
}

/// RGB of pixel (row, col) of a frame `width` wide.
pub(crate) fn pixel(frame: &[u8], width: usize, r: usize, c: usize) -> [u8; 3] {
    let i = (r * width + c) * 3;
    [frame[i], frame[i + 1], frame[i + 2]]
}
