//! One renderer drawing a whole lap of seed 0: the frames it keeps state between (the cached
//! score readout) must equal those of a fresh renderer, whatever the score and the bars do.
//! Also the fixed workload for counting the renderer's instructions with callgrind:
//! `valgrind --tool=callgrind --toggle-collect='kerb_env::render_observation'`.

mod render_common;

use kerb_env::{FRAME_BYTES, Renderer, Scene, render_observation};
use render_common::*;

/// The seed-0 scene with the car at track point `i`, moving at `speed`, showing `score`.
fn scene_at<'a>(
    road: &'a [kerb_env::RoadPolygon],
    points: &[Point],
    i: usize,
    score: f64,
    speed: f64,
) -> Scene<'a> {
    let p = points[i % points.len()];
    let mut scene = seed0_step60(road, points);
    scene.car = car_at(p.x, p.y, p.beta);
    scene.car.speed = speed;
    scene.time = 2.0;
    scene.score = score;
    scene
}

#[test]
fn a_lap_drawn_by_one_renderer_matches_fresh_renderers() {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let mut frame = vec![0u8; FRAME_BYTES];
    // The first lap at a constant score (the readout is reused from the first frame on),
    // then one whose score changes every few frames and whose speed bar grows from nothing
    // up into the world, across the readout's columns' neighbours.
    for i in 0..points.len() {
        render_observation(&scene_at(&road, &points, i, 6.27, 50.0), &mut frame);
    }
    let mut kept = Renderer::observation();
    for i in 0..points.len() {
        let score = (i / 3) as f64 * 7.3 - 40.0;
        let speed = i as f64 * 0.9;
        let scene = scene_at(&road, &points, i, score, speed);
        render_observation(&scene, &mut frame);
        let fresh = Renderer::observation().render_to_vec(&scene);
        assert_eq!(frame, fresh, "frame {i} via render_observation");
        assert_eq!(
            kept.render_to_vec(&scene),
            fresh,
            "frame {i} via one Renderer"
        );
    }
}
