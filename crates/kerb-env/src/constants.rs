//! Every constant of Gymnasium's CarRacing-v3 (spec §1), shared by the track generator, the car,
//! and the renderer.

use std::f64::consts::PI;

/// Observation width in pixels.
pub const STATE_W: usize = 96;
/// Observation height in pixels.
pub const STATE_H: usize = 96;
/// Bytes in one RGB observation (H×W×3, row 0 at the top).
pub const FRAME_BYTES: usize = STATE_W * STATE_H * 3;
/// Width of the `rgb_array` video render.
pub const VIDEO_W: usize = 600;
/// Height of the `rgb_array` video render.
pub const VIDEO_H: usize = 400;
/// Width of the reference's internal drawing surface.
pub const WINDOW_W: f64 = 1000.0;
/// Height of the reference's internal drawing surface.
pub const WINDOW_H: f64 = 800.0;
/// Track scale factor.
pub(crate) const SCALE: f64 = 6.0;
/// Nominal track radius.
pub(crate) const TRACK_RAD: f64 = 900.0 / SCALE;
/// Half size of the square world; leaving it ends the episode with −100.
pub(crate) const PLAYFIELD: f64 = 2000.0 / SCALE;
/// Physics and env rate.
pub(crate) const FPS: f64 = 50.0;
/// Physics time step.
pub(crate) const DT: f64 = 1.0 / FPS;
/// Camera zoom once the zoom-in animation is over (× SCALE gives px per unit).
pub(crate) const ZOOM: f64 = 2.7;
/// Centre-line step length.
pub(crate) const TRACK_DETAIL_STEP: f64 = 21.0 / SCALE;
/// Maximum heading change per centre-line step.
pub(crate) const TRACK_TURN_RATE: f64 = 0.31;
/// HALF the road width.
pub(crate) const TRACK_WIDTH: f64 = 40.0 / SCALE;
/// Curb width.
pub(crate) const BORDER: f64 = 8.0 / SCALE;
/// Consecutive same-direction turn steps that earn a curb.
pub(crate) const BORDER_MIN_COUNT: usize = 4;
/// Side of one grass square.
pub(crate) const GRASS_DIM: f64 = PLAYFIELD / 20.0;
/// Number of track control points.
pub(crate) const CHECKPOINTS: usize = 12;
/// Polar angle of the start/finish line.
pub(crate) const START_ALPHA: f64 = 2.0 * PI * -0.5 / CHECKPOINTS as f64;
/// Default episode length limit (Gymnasium's TimeLimit).
pub const MAX_EPISODE_STEPS: u32 = 1000;
/// Default fraction of tiles for the (fixed) lap rule.
pub(crate) const LAP_COMPLETE_PERCENT: f64 = 0.95;
/// Reward for visiting every tile (split evenly over the tiles).
pub(crate) const TRACK_REWARD: f64 = 1000.0;
/// Reward charged every step.
pub(crate) const STEP_PENALTY: f64 = 0.1;
/// Reward of the step that leaves the playfield.
pub(crate) const OFF_PLAYFIELD_REWARD: f64 = -100.0;

/// Car size factor: car geometry below is in "car pixels" times this.
pub(crate) const CAR_SIZE: f64 = 0.02;
/// Engine power.
pub(crate) const ENGINE_POWER: f64 = 100_000_000.0 * CAR_SIZE * CAR_SIZE;
/// Wheel spin moment of inertia.
pub(crate) const WHEEL_MOMENT_OF_INERTIA: f64 = 4000.0 * CAR_SIZE * CAR_SIZE;
/// Tyre friction limit on road; grass uses 0.6 of it.
pub(crate) const FRICTION_LIMIT: f64 = 1_000_000.0 * CAR_SIZE * CAR_SIZE;
/// Friction factor off the road.
pub(crate) const GRASS_FRICTION_FACTOR: f64 = 0.6;
/// Wheel radius in units.
pub(crate) const WHEEL_R: f64 = 27.0 * CAR_SIZE;
/// Wheel half width in units.
pub(crate) const WHEEL_W: f64 = 14.0 * CAR_SIZE;
/// Slip force gain (205000·SIZE², exactly 82).
pub(crate) const FORCE_GAIN: f64 = 82.0;
/// Spin removed per step at full brake (rad/s).
pub(crate) const BRAKE_FORCE: f64 = 15.0;
/// Steering motor torque limit.
pub(crate) const STEER_MOTOR_TORQUE: f64 = 180.0 * 900.0 * CAR_SIZE * CAR_SIZE;
/// Steering joint limit (±rad).
pub(crate) const STEER_LIMIT: f64 = 0.4;
/// Maximum gas increase per step.
pub(crate) const GAS_RAMP: f64 = 0.1;
/// Hull density.
pub(crate) const HULL_DENSITY: f64 = 1.0;
/// Wheel density.
pub(crate) const WHEEL_DENSITY: f64 = 0.1;

/// Wheel anchors in the hull frame (units; +y forward, +x right): front-left, front-right,
/// rear-left, rear-right. The index is used everywhere (0 and 1 steer, 2 and 3 drive).
pub(crate) const WHEEL_POS: [[f64; 2]; 4] = [
    [-55.0 * CAR_SIZE, 80.0 * CAR_SIZE],
    [55.0 * CAR_SIZE, 80.0 * CAR_SIZE],
    [-55.0 * CAR_SIZE, -82.0 * CAR_SIZE],
    [55.0 * CAR_SIZE, -82.0 * CAR_SIZE],
];

/// The hull's four convex polygons in car pixels (multiply by [`CAR_SIZE`]), in the reference's
/// order: front spoiler, nose, cabin, rear.
pub(crate) const HULL_POLYGONS_PX: [&[[f64; 2]]; 4] = [
    &[[-60.0, 130.0], [60.0, 130.0], [60.0, 110.0], [-60.0, 110.0]],
    &[[-15.0, 120.0], [15.0, 120.0], [20.0, 20.0], [-20.0, 20.0]],
    &[
        [25.0, 20.0],
        [50.0, -10.0],
        [50.0, -40.0],
        [20.0, -90.0],
        [-20.0, -90.0],
        [-50.0, -40.0],
        [-50.0, -10.0],
        [-25.0, 20.0],
    ],
    &[
        [-50.0, -120.0],
        [50.0, -120.0],
        [50.0, -90.0],
        [-50.0, -90.0],
    ],
];

/// An RGB colour with float channels, truncated to integers when drawn (as the reference).
pub type Colour = [f64; 3];

/// Plain road colour; tile i is drawn with + (i mod 3)·2.55 until first touched.
pub(crate) const ROAD_COLOUR: Colour = [102.0, 102.0, 102.0];
/// Playfield background colour.
pub(crate) const BACKGROUND_COLOUR: Colour = [102.0, 204.0, 102.0];
/// Grass square colour.
pub(crate) const GRASS_COLOUR: Colour = [102.0, 230.0, 102.0];
/// Hull colour.
pub(crate) const HULL_COLOUR: Colour = [204.0, 0.0, 0.0];
/// Wheel colour.
pub(crate) const WHEEL_COLOUR: Colour = [0.0, 0.0, 0.0];
/// Wheel tread stripe colour.
pub(crate) const TREAD_COLOUR: Colour = [77.0, 77.0, 77.0];
/// Curb colour on even tiles.
pub(crate) const CURB_WHITE: Colour = [255.0, 255.0, 255.0];
/// Curb colour on odd tiles.
pub(crate) const CURB_RED: Colour = [255.0, 0.0, 0.0];
