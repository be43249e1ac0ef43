//! How long one observation takes: the car driven around the whole seed-0 track at full zoom
//! (the training case) and during the zoom-in (every polygon in view, the worst case).
//! Prints µs per frame; run with `--nocapture` to see them.

mod render_common;

use std::time::Instant;

use kerb::env::FRAME_BYTES;
use kerb::env::render::{Renderer, Scene, render_observation};
use render_common::*;

/// Mean µs per frame over `frames` frames, the car at successive track points.
fn time_lap(time: f64, frames: usize, draw: &mut dyn FnMut(&Scene<'_>, &mut [u8])) -> f64 {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let mut out = vec![0u8; FRAME_BYTES];
    let scene_at = |i: usize| {
        let p = points[i % points.len()];
        let mut scene = seed0_step60(&road, &points);
        scene.car = car_at(p.x, p.y, p.beta);
        scene.car.speed = 50.0;
        scene.time = time;
        scene
    };
    draw(&scene_at(0), &mut out);
    let start = Instant::now();
    for i in 0..frames {
        draw(&scene_at(i), &mut out);
    }
    start.elapsed().as_secs_f64() * 1e6 / frames as f64
}

#[test]
fn observation_cost_per_frame() {
    let mut renderer = Renderer::observation();
    let mut draw = |s: &Scene<'_>, out: &mut [u8]| renderer.render(s, out).unwrap();
    let full_zoom = time_lap(2.0, 638, &mut draw);
    let zoom_in = time_lap(0.02, 100, &mut draw);
    let mut free = |s: &Scene<'_>, out: &mut [u8]| render_observation(s, out);
    let free_fn = time_lap(2.0, 319, &mut free);
    println!(
        "96x96 observation: {full_zoom:.1} µs/frame at full zoom (Renderer), \
         {free_fn:.1} µs via render_observation, {zoom_in:.1} µs while zoomed out"
    );
    // Loose bounds that still catch a lost cull or per-frame allocation in a dev build.
    assert!(full_zoom < 500.0, "{full_zoom} µs per frame");
    assert!(zoom_in < 2000.0, "{zoom_in} µs per frame");
}
