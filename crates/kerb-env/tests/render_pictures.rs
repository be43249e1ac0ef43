//! Rendered frames through the picture writers: PNG round trip, an animated GIF of a short
//! drive, and the 600×400 video frame's geometry.

mod render_common;

use kerb_env::{
    FRAME_BYTES, GifRecorder, Renderer, STATE_H, STATE_W, read_png, render_frame,
    render_observation, write_png,
};
use render_common::*;

#[test]
fn rendered_observation_round_trips_through_png() {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let mut frame = vec![0; FRAME_BYTES];
    render_observation(&seed0_step60(&road, &points), &mut frame);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("obs.png");
    write_png(&path, STATE_W, STATE_H, &frame).unwrap();
    let back = read_png(&path).unwrap();
    assert_eq!((back.width(), back.height()), (STATE_W, STATE_H));
    assert_eq!(back.pixels(), frame.as_slice());
}

#[test]
fn a_short_drive_becomes_an_animated_gif() {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let mut renderer = Renderer::observation();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drive.gif");
    let mut gif = GifRecorder::create(&path, STATE_W, STATE_H, 2).unwrap();
    for i in 0..10 {
        let p = points[i];
        let mut scene = seed0_step60(&road, &points);
        scene.car = car_at(p.x, p.y, p.beta);
        scene.time = time_after(i as u32);
        gif.push(&renderer.render_to_vec(&scene)).unwrap();
    }
    gif.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    let frames = bytes.windows(2).filter(|w| w == &[0x21, 0xF9]).count();
    assert!(frames >= 10, "{frames} graphic control blocks");
}

#[test]
fn video_frame_shows_the_same_view_at_600x400() {
    let points = seed0_track();
    let road = road(&points, &[0, 1]);
    let frame = render_frame(&seed0_step60(&road, &points), 600, 400);
    assert_eq!(frame.len(), 600 * 400 * 3);
    // Hull origin at surface (500, 600) → (300, 300); the cabin covers it.
    assert_eq!(pixel(&frame, 600, 300, 300), [202, 0, 0]);
    // The strip from surface row 700 is rows 350..400, black but for the score box.
    for (r, c) in [(350, 300), (399, 599), (360, 100)] {
        assert_eq!(pixel(&frame, 600, r, c), [0, 0, 0], "bar at {r},{c}");
    }
    assert_eq!(pixel(&frame, 600, 349, 100), [100, 202, 100]);
    // Road stripes as in the observation: the tile ahead of tile 1 (+5.1) at row ~270.
    assert_eq!(pixel(&frame, 600, 260, 300), [105, 105, 105]);
}
