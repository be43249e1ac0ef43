//! The renderer's unit tests: geometry, the score readout, coverage and the kernels.

use super::coverage::{Coverage, Kernels, Samples, covers_rect, fill_run};
use super::geometry::{Bar, indicator_bars, tread_stripe};
use super::palette::{EDGE, Palette};
use super::score::{SCORE_TEXT_MAX, format_score};

use super::*;
use crate::constants::{BACKGROUND_COLOUR, GRASS_COLOUR};

fn parked_car(x: f64, y: f64, angle: f64) -> CarView {
    let (sin, cos) = angle.sin_cos();
    let mut car = CarView {
        hull: Pose { x, y, angle },
        ..CarView::default()
    };
    for (wheel, [wx, wy]) in car
        .wheels
        .iter_mut()
        .zip(super::super::constants::WHEEL_POS)
    {
        wheel.pose = Pose {
            x: x + cos * wx - sin * wy,
            y: y + sin * wx + cos * wy,
            angle,
        };
    }
    car
}

fn scene(road: &[RoadPolygon], car: CarView, time: f64) -> Scene<'_> {
    Scene {
        road,
        background: BACKGROUND_COLOUR,
        grass: GRASS_COLOUR,
        car,
        time,
        score: 0.0,
    }
}

fn pixel(frame: &[u8], width: usize, r: usize, c: usize) -> [u8; 3] {
    let i = (r * width + c) * 3;
    [frame[i], frame[i + 1], frame[i + 2]]
}

/// Random convex quads (rotated rectangles, some grown, some partly off the frame)
/// filled with the AVX2 row kernels and the portable ones give the same coverage.
#[test]
fn vector_and_portable_row_kernels_agree() {
    if !crate::simd::has_avx2() {
        eprintln!("no AVX2 on this CPU: only the portable kernels exist here");
        return;
    }
    let mut rng = crate::rng::Pcg64::from_seed(7);
    let mut fast = Coverage::new(96, 96);
    let mut portable = Coverage::new(96, 96);
    let mut edge_pixels = 0;
    for round in 0..400 {
        fast.clear(0);
        portable.clear(0);
        for idx in 1..=6 {
            let [cx, cy] = [rng.uniform(-10.0, 106.0), rng.uniform(-10.0, 106.0)];
            let [hw, hh] = [rng.uniform(0.2, 30.0), rng.uniform(0.2, 30.0)];
            let (sin, cos) = rng.uniform(0.0, std::f64::consts::TAU).sin_cos();
            let quad = [[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]]
                .map(|[x, y]| [cx + cos * x - sin * y, cy + sin * x + cos * y]);
            let grow = if round % 2 == 0 {
                [0.0; 2]
            } else {
                [0.08, 0.12]
            };
            fast.fill_convex_with(&quad, idx, 0..96, grow, Kernels::Fastest);
            portable.fill_convex_with(&quad, idx, 0..96, grow, Kernels::Portable);
        }
        assert_eq!(fast.flat, portable.flat, "round {round}");
        for (i, &f) in fast.flat.iter().enumerate() {
            if f == EDGE {
                assert_eq!(
                    fast.samples[i], portable.samples[i],
                    "round {round} pixel {i}"
                );
                edge_pixels += 1;
            }
        }
    }
    assert!(
        edge_pixels > 10_000,
        "the quads should leave many edge pixels"
    );
}

#[test]
fn fill_run_writes_exactly_its_run() {
    for len in 0..=120 {
        for start in 0..3 {
            let mut buf = vec![7u8; 130];
            fill_run(&mut buf[start..start + len], 9);
            let mut want = vec![7u8; 130];
            want[start..start + len].fill(9);
            assert_eq!(buf, want, "length {len} at {start}");
        }
    }
}

#[test]
fn zoom_animation_matches_the_spec() {
    assert!((zoom_at(0.02) - 0.912).abs() < 1e-12);
    assert!((zoom_at(0.04) - zoom_at(0.02) - 0.312).abs() < 1e-12);
    // 2.7·6 is 16.200000000000003 in f64, in the reference as here.
    assert_eq!(zoom_at(1.0), ZOOM * SCALE);
    assert_eq!(zoom_at(5.0), ZOOM * SCALE);
    assert!((zoom_at(1.0) - 16.2).abs() < 1e-12);
}

#[test]
fn score_is_formatted_like_gymnasium() {
    let text = |score: f64| {
        let mut buf = [0u8; SCORE_TEXT_MAX];
        let n = format_score(score, &mut buf);
        String::from_utf8(buf[..n].to_vec()).unwrap()
    };
    assert_eq!(text(6.27), "0006");
    assert_eq!(text(-9.6), "-010");
    assert_eq!(text(-0.4), "-000");
    assert_eq!(text(0.5), "0000");
    assert_eq!(text(2.5), "0002");
    assert_eq!(text(912.3), "0912");
    assert_eq!(text(12345.0), "12345");
    assert_eq!(text(f64::NAN), "0000");
    assert_eq!(text(-1e300), "-9999999");
}

#[test]
fn vector_and_portable_resolves_agree() {
    let mut rng = crate::rng::Pcg64::from_seed(11);
    // Sizes that end mid-group and mid-quad; palettes that fill one table, both, or
    // overflow them (the vector pass then leaves everything to the portable one).
    for (round, (width, height, colours)) in [(96, 96, 1), (96, 96, 16), (96, 96, 17)]
        .into_iter()
        .chain([(96, 96, 32), (7, 5, 32), (13, 3, 9), (96, 96, 40)])
        .enumerate()
    {
        let mut palette = Palette::default();
        for _ in 0..colours {
            palette.intern([0; 3].map(|_| rng.uniform(0.0, 255.0).floor()));
        }
        let mut cover = Coverage::new(width, height);
        for i in 0..width * height {
            let pick = rng.uniform(0.0, colours as f64 + 1.0) as usize;
            cover.flat[i] = if pick >= colours { EDGE } else { pick as u8 };
            if cover.flat[i] == EDGE {
                cover.edge_pixels.push(i);
                cover.samples[i] = Samples::from_le_bytes(
                    [0; 8].map(|_| rng.uniform(0.0, palette.len as f64) as u8),
                );
            }
        }
        let [mut fast, mut portable] = [vec![1; width * height * 3], vec![2; width * height * 3]];
        cover.resolve_with(&palette, &mut fast, Kernels::Fastest);
        cover.resolve_with(&palette, &mut portable, Kernels::Portable);
        assert_eq!(
            fast, portable,
            "round {round}: {width}×{height}, {colours} colours"
        );
    }
}

#[test]
fn a_pixel_aligned_square_is_exact_and_a_half_covered_one_is_half() {
    let mut cover = Coverage::new(8, 8);
    let mut palette = Palette::default();
    let black = palette.intern([0.0; 3]);
    let white = palette.intern([202.0; 3]);
    cover.clear(black);
    cover.fill_convex(
        &[[2.0, 2.0], [5.0, 2.0], [5.0, 4.0], [2.0, 4.0]],
        white,
        0..8,
        [0.0; 2],
    );
    cover.fill_convex(
        &[[6.5, 0.0], [8.0, 0.0], [8.0, 1.0], [6.5, 1.0]],
        white,
        0..8,
        [0.0; 2],
    );
    let mut out = vec![0; 8 * 8 * 3];
    cover.resolve(&palette, &mut out);
    for r in 0..8 {
        for c in 0..6 {
            let inside = (2..4).contains(&r) && (2..5).contains(&c);
            let want = if inside { 200 } else { 0 };
            assert_eq!(pixel(&out, 8, r, c), [want; 3], "pixel {r},{c}");
        }
    }
    // Half of pixel (0, 6) is white: (202·8 + 8)/16 − 2 = 99.
    assert_eq!(pixel(&out, 8, 0, 6), [99; 3]);
    assert_eq!(pixel(&out, 8, 0, 7), [200; 3]);
}

#[test]
fn grow_widens_by_the_given_pixels_and_covering_polygons_fill_flat() {
    let mut cover = Coverage::new(8, 4);
    let mut palette = Palette::default();
    let black = palette.intern([0.0; 3]);
    let white = palette.intern([202.0; 3]);
    cover.clear(black);
    // [3, 5] × [1, 3] grown by half a pixel: columns 2 and 5 and rows 0 and 3 are half
    // covered, the four pixels inside fully.
    let square = [[3.0, 1.0], [5.0, 1.0], [5.0, 3.0], [3.0, 3.0]];
    cover.fill_convex(&square, white, 0..4, [0.5, 0.5]);
    let mut out = vec![0; 8 * 4 * 3];
    cover.resolve(&palette, &mut out);
    assert_eq!(pixel(&out, 8, 1, 3), [200; 3]);
    assert_eq!(pixel(&out, 8, 2, 4), [200; 3]);
    assert_eq!(pixel(&out, 8, 1, 2), [99; 3]);
    assert_eq!(pixel(&out, 8, 0, 4), [99; 3]);
    assert_eq!(pixel(&out, 8, 1, 6), [0; 3]);
    let big = [[-1.0, -1.0], [9.0, -1.0], [9.0, 5.0], [-1.0, 5.0]];
    assert!(covers_rect(&big, [8.0, 0.0, 4.0]));
    assert!(!covers_rect(&square, [8.0, 0.0, 4.0]));
    assert!(!covers_rect(&big[..2], [8.0, 0.0, 4.0]));
}

#[test]
fn later_polygons_replace_samples_without_seams() {
    // Two quads sharing a diagonal edge cover the pixels entirely between them, so no
    // background may show through along the seam.
    let mut cover = Coverage::new(6, 6);
    let mut palette = Palette::default();
    let green = palette.intern([0.0, 200.0, 0.0]);
    let grey = palette.intern([100.0; 3]);
    cover.clear(green);
    cover.fill_convex(&[[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]], grey, 0..6, [0.0; 2]);
    cover.fill_convex(&[[6.0, 0.0], [6.0, 6.0], [0.0, 6.0]], grey, 0..6, [0.0; 2]);
    let mut out = vec![0; 6 * 6 * 3];
    cover.resolve(&palette, &mut out);
    assert!(out.chunks(3).all(|p| p == [98, 98, 98]));
}

#[test]
fn hostile_polygons_neither_panic_nor_draw_outside() {
    let mut cover = Coverage::new(4, 4);
    let mut palette = Palette::default();
    let black = palette.intern([0.0; 3]);
    let red = palette.intern([255.0, 0.0, 0.0]);
    cover.clear(black);
    let nan = f64::NAN;
    cover.fill_convex(&[[nan, 0.0], [1.0, nan], [2.0, 2.0]], red, 0..4, [0.0; 2]);
    cover.fill_convex(
        &[[-1e300, -1e300], [1e300, -1e300], [0.0, -1e299]],
        red,
        0..4,
        [0.0; 2],
    );
    cover.fill_convex(&[[1.0, 1.0]], red, 0..4, [0.0; 2]);
    cover.fill_convex(&[], red, 0..4, [0.0; 2]);
    assert!(cover.flat.iter().all(|&f| f == black));
    cover.fill_convex(
        &[[-1e300, -1e300], [1e300, -1e300], [0.0, 1e300]],
        red,
        0..2,
        [0.0; 2],
    );
    assert!(cover.flat[..8].iter().all(|&f| f == red));
    assert!(cover.flat[8..].iter().all(|&f| f == black));
}

#[test]
fn palette_truncates_and_survives_overflow() {
    let mut palette = Palette::default();
    assert_eq!(palette.intern([102.0, 104.55, 107.1]), 0);
    assert_eq!(palette.packed[0], 102 | 104 << 16 | 107 << 32);
    assert_eq!(palette.intern([102.9, 104.0, 107.99]), 0);
    for v in 0..300 {
        palette.intern([f64::from(v), 0.0, 1.0]);
    }
    assert_eq!(palette.len, 255);
    assert_eq!(palette.intern([1.0, 2.0, 3.0]), EDGE - 1);
    assert_eq!(palette.intern([-5.0, 0.2, 1.9]), 1);
    let mut fresh = Palette::default();
    fresh.intern([-5.0, 400.0, f64::NAN]);
    assert_eq!(fresh.biased[0], [0, 253, 0, 0]);
}

#[test]
fn tread_stripe_follows_the_reference_rule() {
    assert!(tread_stripe(0.5).is_none());
    let s = tread_stripe(0.0).unwrap();
    assert!((s[0][1] - WHEEL_R).abs() < 1e-12 && (s[2][1] - WHEEL_R).abs() < 1e-12);
    let s = tread_stripe(std::f64::consts::PI).unwrap();
    assert!(s[0][1] < 0.0 && s[2][1] < 0.0);
}

#[test]
fn bars_appear_above_threshold_only() {
    let mut car = CarView::default();
    assert_eq!(indicator_bars(&car).count(), 0);
    car.speed = 100.0;
    car.steering_angle = -0.42;
    car.wheels[3].omega = 5e-5;
    let bars: Vec<Bar> = indicator_bars(&car).collect();
    assert_eq!(bars.len(), 2);
    assert_eq!(bars[0].rect.y0, 740.0);
    assert_eq!(bars[0].rect.x0, 125.0);
    assert!((bars[1].rect.x1 - 605.0).abs() < 1e-9);
}

#[test]
fn car_sits_at_column_48_row_72_nose_up() {
    let car = parked_car(10.0, -3.0, 0.7);
    let mut renderer = Renderer::observation();
    let frame = renderer.render_to_vec(&scene(&[], car, 2.0));
    // The cabin (car y −1.8..0.4, x ±1) covers these four pixels entirely.
    for (r, c) in [(72, 47), (72, 48), (73, 47), (73, 48)] {
        assert_eq!(pixel(&frame, 96, r, c), [202, 0, 0], "hull at {r},{c}");
    }
    let reddish = |r: usize, c: usize| {
        let [red, green, _] = pixel(&frame, 96, r, c);
        red > green
    };
    let rows: Vec<usize> = (60..84)
        .filter(|&r| (40..56).any(|c| reddish(r, c)))
        .collect();
    // Spoiler top at car y 2.6 → row 66.95, rear end at y −2.4 → row 76.67.
    assert_eq!((rows[0], rows[rows.len() - 1]), (67, 76));
    // Nose up: the wide spoiler is on top (row 67), the narrow nose below it (row 69).
    assert!(reddish(67, 46) && reddish(67, 49));
    assert!(!reddish(69, 46) && !reddish(69, 49) && reddish(69, 47));
}

#[test]
fn wrong_buffer_and_frame_sizes_are_errors() {
    let mut renderer = Renderer::observation();
    let mut small = vec![0; 10];
    let err = renderer.render(&scene(&[], CarView::default(), 0.0), &mut small);
    assert!(matches!(err, Err(RenderError::BufferSize { got: 10, .. })));
    assert!(Renderer::new(0, 5).is_err());
    assert!(render_frame(&scene(&[], CarView::default(), 0.0), 0, 0).is_empty());
    render_observation(&scene(&[], CarView::default(), 0.0), &mut small);
    assert!(small.iter().all(|&b| b == 0));
}
