//! The 96×96 observation against Gymnasium's: geometry, flat colours, and the seed-0 frame
//! after 60 no-op steps pixel by pixel.

mod render_common;

use kerb_env::{FRAME_BYTES, Renderer, STATE_W};
use render_common::*;

fn our_seed0_frame() -> Vec<u8> {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    Renderer::observation().render_to_vec(&seed0_step60(&road, &points))
}

#[test]
fn the_scene_builder_reproduces_the_reference_track() {
    let points = seed0_track();
    let road = road(&points, &[]);
    assert_eq!(points.len(), 319);
    assert_eq!(road.len() - points.len(), 75, "curbs on seed 0");
}

/// Per-pixel agreement of two frames.
struct Agreement {
    equal: f64,
    within_8: f64,
    mean_abs: f64,
    max_abs: u8,
}

fn agreement(a: &[u8], b: &[u8], rows: std::ops::Range<usize>) -> Agreement {
    let (mut equal, mut within, mut sum, mut max, mut n) = (0, 0, 0u64, 0u8, 0);
    for r in rows {
        for c in 0..STATE_W {
            let (pa, pb) = (pixel(a, STATE_W, r, c), pixel(b, STATE_W, r, c));
            let d = (0..3).map(|k| pa[k].abs_diff(pb[k])).max().unwrap();
            equal += usize::from(d == 0);
            within += usize::from(d <= 8);
            sum += (0..3)
                .map(|k| u64::from(pa[k].abs_diff(pb[k])))
                .sum::<u64>();
            max = max.max(d);
            n += 1;
        }
    }
    Agreement {
        equal: equal as f64 / n as f64,
        within_8: within as f64 / n as f64,
        mean_abs: sum as f64 / (3 * n) as f64,
        max_abs: max,
    }
}

#[test]
fn seed0_step60_matches_gymnasium() {
    let ours = our_seed0_frame();
    let reference = reference_frame();
    assert_eq!(ours.len(), FRAME_BYTES);
    let all = agreement(&ours, &reference, 0..96);
    let world = agreement(&ours, &reference, 0..84);
    for (name, a) in [("whole frame", &all), ("world rows 0-83", &world)] {
        println!(
            "{name}: {:.2}% pixels equal, {:.2}% within ±8, mean |Δ| {:.3}, max |Δ| {}",
            100.0 * a.equal,
            100.0 * a.within_8,
            a.mean_abs,
            a.max_abs
        );
    }
    // Measured: 93.5% equal, 99.36% within ±8 (world rows: 93.2%, 99.83%, mean |Δ| 0.066,
    // max 13). Flat areas are exact, so only edge pixels (~7% of this frame) may differ:
    // our 8 samples resolve coverage in 1/8 steps (13 levels on a 102-level road/grass
    // edge) and we skip the reference's anti-aliased outlines (§8.3, up to 18 levels).
    // The thresholds leave room for that and nothing more: a half-pixel shift of the
    // camera or a wrong colour anywhere would break them. The score glyphs are our own
    // design and blur differently, hence the looser whole-frame bound.
    assert!(all.equal > 0.92, "equal {:.4}", all.equal);
    assert!(world.equal > 0.92, "world equal {:.4}", world.equal);
    assert!(all.within_8 > 0.99, "within ±8 {:.4}", all.within_8);
    assert!(
        world.within_8 > 0.995,
        "world within ±8 {:.4}",
        world.within_8
    );
    assert!(
        world.mean_abs < 0.15,
        "world mean |Δ| {:.3}",
        world.mean_abs
    );
    assert!(world.max_abs <= 24, "world max |Δ| {}", world.max_abs);
}

#[test]
fn flat_areas_have_the_reference_colours() {
    let ours = our_seed0_frame();
    let reference = reference_frame();
    // (row, col, colour): background, a grass square, the three road stripes, the bar.
    let probes = [
        (40, 10, [100, 202, 100]),
        (20, 25, [100, 228, 100]),
        (54, 48, [100, 100, 100]),
        (48, 48, [102, 102, 102]),
        (41, 48, [105, 105, 105]),
        (80, 48, [100, 100, 100]),
    ];
    for (r, c, colour) in probes {
        assert_eq!(
            pixel(&reference, STATE_W, r, c),
            colour,
            "reference at {r},{c}"
        );
        assert_eq!(pixel(&ours, STATE_W, r, c), colour, "ours at {r},{c}");
    }
    // The indicator strip is black outside the score patch (no bars: the car is at rest).
    for r in 84..96 {
        for c in 0..STATE_W {
            let in_score = (86..94).contains(&r) && c < 12;
            if !in_score {
                assert_eq!(pixel(&ours, STATE_W, r, c), [0, 0, 0], "bar at {r},{c}");
                assert_eq!(pixel(&reference, STATE_W, r, c), [0, 0, 0]);
            }
        }
    }
    // Our score glyphs light the same patch as the reference's font.
    let lit = |f: &[u8], r: usize, c: usize| pixel(f, STATE_W, r, c)[1] > 40;
    for (r, c) in [(88, 2), (89, 5), (90, 8)] {
        assert!(
            lit(&reference, r, c) && lit(&ours, r, c),
            "score at {r},{c}"
        );
    }
}

#[test]
fn hull_is_where_the_reference_draws_it() {
    let ours = our_seed0_frame();
    let reference = reference_frame();
    // Fully covered cabin pixels: pure hull colour (204,0,0) − 2 in both frames.
    for (r, c) in [(72, 47), (72, 48), (73, 47), (73, 48)] {
        assert_eq!(
            pixel(&reference, STATE_W, r, c),
            [202, 0, 0],
            "reference {r},{c}"
        );
        assert_eq!(pixel(&ours, STATE_W, r, c), [202, 0, 0], "ours {r},{c}");
    }
}

#[test]
fn zoom_in_shows_the_whole_track_and_black_outside() {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let mut scene = seed0_step60(&road, &points);
    scene.time = time_after(0);
    let frame = Renderer::observation().render_to_vec(&scene);
    // At zoom 0.912 (0.088 px per unit across, 0.109 down) the car at (220, −52) sees the
    // playfield's top edge (y = 333) near row 72 − 385·0.109 ≈ 30 and its right edge
    // (x = 333) near column 48 + 113·0.088 ≈ 58; beyond them the surface stays black.
    assert_eq!(pixel(&frame, STATE_W, 10, 10), [0, 0, 0]);
    assert_eq!(pixel(&frame, STATE_W, 60, 90), [0, 0, 0]);
    let green = |p: [u8; 3]| p == [100, 202, 100] || p == [100, 228, 100];
    assert!(green(pixel(&frame, STATE_W, 40, 20)));
    assert!(green(pixel(&frame, STATE_W, 78, 40)));
    let road_pixels = (0..84 * STATE_W)
        .filter(|&i| {
            let p = pixel(&frame, STATE_W, i / STATE_W, i % STATE_W);
            // Road (grey) blended with grass: red stays ~100, green drops well below 202.
            p[0] >= 95 && p[1] < 180
        })
        .count();
    assert!(
        road_pixels > 100,
        "the whole track is in view ({road_pixels} road pixels)"
    );
}
