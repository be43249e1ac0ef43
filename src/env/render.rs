//! Drawing the scene: the 96×96 RGB observation rasterised directly with area coverage
//! (spec §8.8), and larger frames (e.g. 600×400) for videos and pictures.
//!
//! The renderer knows nothing of physics: the env hands it a [`Scene`] each frame.

use super::constants::Colour;

/// A pose in the world: position and angle (CCW radians).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Pose {
    /// World x.
    pub x: f64,
    /// World y.
    pub y: f64,
    /// Orientation, CCW radians (0 = car nose towards +y).
    pub angle: f64,
}

/// One wheel as drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WheelView {
    /// The wheel body's pose.
    pub pose: Pose,
    /// Rolling phase (rad), for the tread stripe.
    pub phase: f64,
    /// Spin rate (rad/s), for the ABS indicator bars.
    pub omega: f64,
}

/// The car as drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CarView {
    /// Hull body origin and angle (the camera follows it).
    pub hull: Pose,
    /// Wheels 0..3 (front-left, front-right, rear-left, rear-right).
    pub wheels: [WheelView; 4],
    /// |hull linear velocity|, for the speed bar.
    pub speed: f64,
    /// Hull angular velocity, for the gyroscope bar.
    pub angular_velocity: f64,
    /// Wheel 0's steering joint angle, for the steering bar.
    pub steering_angle: f64,
}

/// One road polygon of the draw list, with its live colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoadPolygon {
    /// The four world-space vertices.
    pub quad: [[f64; 2]; 4],
    /// Current colour (tiles lose their stripe when touched).
    pub colour: Colour,
}

/// Everything one frame shows.
#[derive(Clone, Copy, Debug)]
pub struct Scene<'a> {
    /// Tiles and curbs in draw order: tile 0, curb 0 (if any), tile 1, …
    pub road: &'a [RoadPolygon],
    /// Background colour of the playfield square.
    pub background: Colour,
    /// Grass square colour.
    pub grass: Colour,
    /// The car.
    pub car: CarView,
    /// Simulated time after this frame's step (drives the zoom-in).
    pub time: f64,
    /// The running episode reward shown in the score box.
    pub score: f64,
}

/// Draws the 96×96 observation into `out` (H×W×3, row 0 at the top).
pub fn render_observation(scene: &Scene<'_>, out: &mut [u8]) {
    let _ = (scene, out);
    todo!("96x96 renderer")
}

/// Draws a `width`×`height` RGB frame of the same view (the whole 1000×800 surface scaled),
/// for videos and pictures.
pub fn render_frame(scene: &Scene<'_>, width: usize, height: usize) -> Vec<u8> {
    let _ = (scene, width, height);
    todo!("large renderer")
}
