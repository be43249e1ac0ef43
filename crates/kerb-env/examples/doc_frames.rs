//! Writes the example frames of `docs/FRAMES.md` into `docs/frames/` (or the directory given
//! as its argument): `cargo run --release -p kerb-env --example doc_frames`. The scenes are
//! the renderer tests' own, built from Gymnasium's seed-0 track.

#[path = "../tests/render_common/mod.rs"]
mod render_common;

use std::path::PathBuf;

use kerb_env::{Renderer, RgbImage, STATE_H, STATE_W, Scene, write_png};
use render_common::*;

/// The directory the frames go to: the argument, else the workspace's `docs/frames`.
fn out_dir() -> PathBuf {
    std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../docs/frames"))
}

fn save(name: &str, width: usize, height: usize, rgb: Vec<u8>, scale: usize) {
    let image = RgbImage::new(width, height, rgb)
        .expect("a frame of its size")
        .upscaled(scale);
    let dir = out_dir();
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let path = dir.join(name);
    write_png(&path, image.width(), image.height(), image.pixels())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    println!("wrote {}", path.display());
}

fn observation(scene: &Scene<'_>) -> Vec<u8> {
    Renderer::observation().render_to_vec(scene)
}

fn main() {
    let points = seed0_track();
    let start_road = road(&points, &[0, 1]);
    let scene = seed0_step60(&start_road, &points);

    let ours = observation(&scene);
    save("seed0_step60_x4.png", STATE_W, STATE_H, ours.clone(), 4);
    save(
        "gym_seed0_step60_x4.png",
        STATE_W,
        STATE_H,
        reference_frame(),
        4,
    );
    let diff: Vec<u8> = ours
        .iter()
        .zip(reference_frame())
        .map(|(a, b)| (a.abs_diff(b)).saturating_mul(8))
        .collect();
    save("seed0_step60_diff_x8_x4.png", STATE_W, STATE_H, diff, 4);

    let mut start = scene;
    start.time = time_after(0);
    save(
        "seed0_reset_x4.png",
        STATE_W,
        STATE_H,
        observation(&start),
        4,
    );

    // A moving car on a curve: 150 tiles in, turned with the track, bars showing.
    let i = 150;
    let p = points[i];
    let mut car = car_at(p.x, p.y, p.beta);
    car.speed = 60.0;
    car.steering_angle = -0.3;
    car.angular_velocity = 0.8;
    for (k, wheel) in car.wheels.iter_mut().enumerate() {
        wheel.omega = 90.0 + 10.0 * k as f64;
        wheel.phase = 2.0 + k as f64;
    }
    let curve_road = road(&points, &(0..=i).collect::<Vec<_>>());
    let curve = Scene {
        road: &curve_road,
        car,
        score: 432.1,
        ..scene
    };
    save(
        "seed0_tile150_x4.png",
        STATE_W,
        STATE_H,
        observation(&curve),
        4,
    );
    let mut video = Renderer::video();
    save(
        "seed0_tile150_video.png",
        600,
        400,
        video.render_to_vec(&curve),
        1,
    );
}
