//! Geometry: the camera that maps the world onto the surface, and the shapes drawn in surface
//! coordinates (grass squares, wheel treads, the indicator bars of spec §8.4).

use super::coverage::{ceil_i32, floor_i32};
use super::{CarView, Pose};
use crate::constants::{Colour, GRASS_DIM, WHEEL_R, WHEEL_W, WINDOW_H, WINDOW_W};

/// Top of the indicator strip in surface rows (after the flip).
pub(super) const BAR_TOP: f64 = 700.0;
/// Where the car sits on the surface before the flip.
pub(super) const CAR_SURFACE: [f64; 2] = [WINDOW_W / 2.0, WINDOW_H / 4.0];
/// Below this magnitude a bar is not drawn, as the reference.
pub(super) const BAR_THRESHOLD: f64 = 1e-4;
/// Surface pixels a polygon may reach past its exact outline: vertex truncation (< 1) plus
/// the half-pixel growth of every fill, with room to spare.
pub(super) const VIEW_MARGIN: f64 = 4.0;
/// Most vertices of any polygon we draw (the hull's cabin has 8).
pub(super) const MAX_VERTICES: usize = 8;

/// An affine map `p ↦ M·p + t` from a body or the world onto the surface.
#[derive(Clone, Copy, Debug)]
pub(super) struct Affine {
    pub(super) m: [f64; 4],
    pub(super) t: [f64; 2],
}

impl Affine {
    pub(super) fn apply(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        [
            self.m[0] * x + self.m[1] * y + self.t[0],
            self.m[2] * x + self.m[3] * y + self.t[1],
        ]
    }
}

/// World → the reference's surface before its vertical flip (§8.2): rotate by −hull.angle
/// about the hull, zoom, put the hull at (500, 200).
#[derive(Clone, Copy, Debug)]
pub(super) struct Camera {
    pub(super) affine: Affine,
}

impl Camera {
    pub(super) fn following(hull: &Pose, zoom: f64) -> Camera {
        let (sin, cos) = (-hull.angle).sin_cos();
        let m = [zoom * cos, -zoom * sin, zoom * sin, zoom * cos];
        let t = [
            CAR_SURFACE[0] - (m[0] * hull.x + m[1] * hull.y),
            CAR_SURFACE[1] - (m[2] * hull.x + m[3] * hull.y),
        ];
        Camera {
            affine: Affine { m, t },
        }
    }

    fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        self.affine.apply(p)
    }

    /// Surface pixels per world unit (the zoom).
    fn zoom(&self) -> f64 {
        self.affine.m[0].hypot(self.affine.m[2])
    }

    /// The world-space bounding box of the surface's world part (x 0..1000, y 100..800
    /// before the flip), widened by a few surface pixels for vertex snapping and the
    /// half-pixel growth of every fill.
    pub(super) fn world_view(&self) -> WorldBox {
        let Affine { m, t } = self.affine;
        let det = m[0] * m[3] - m[1] * m[2];
        if !det.is_normal() {
            return WorldBox([
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::INFINITY,
            ]);
        }
        let inverse = |[x, y]: [f64; 2]| {
            let (x, y) = (x - t[0], y - t[1]);
            [(m[3] * x - m[1] * y) / det, (m[0] * y - m[2] * x) / det]
        };
        let (top, bottom) = (WINDOW_H - BAR_TOP, WINDOW_H);
        let corners = [
            [0.0, top],
            [WINDOW_W, top],
            [WINDOW_W, bottom],
            [0.0, bottom],
        ];
        let margin = VIEW_MARGIN / self.zoom();
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for [x, y] in corners.map(inverse) {
            b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
        }
        WorldBox([b[0] - margin, b[1] - margin, b[2] + margin, b[3] + margin])
    }

    /// Body-local → surface for a body at `pose`.
    pub(super) fn then_body(&self, pose: &Pose) -> Affine {
        let (sin, cos) = pose.angle.sin_cos();
        let m = self.affine.m;
        let [tx, ty] = self.apply([pose.x, pose.y]);
        Affine {
            m: [
                m[0] * cos + m[1] * sin,
                -m[0] * sin + m[1] * cos,
                m[2] * cos + m[3] * sin,
                -m[2] * sin + m[3] * cos,
            ],
            t: [tx, ty],
        }
    }
}

/// An axis-aligned box in world units: [min_x, min_y, max_x, max_y].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct WorldBox([f64; 4]);

impl WorldBox {
    /// The bounding box of `quad`.
    pub(super) fn around(quad: &[[f64; 2]; 4]) -> WorldBox {
        WorldBox(crate::tiles::bounds_of(quad))
    }

    /// Whether the two boxes share a point.
    pub(super) fn meets(&self, other: &WorldBox) -> bool {
        let [x0, y0, x1, y1] = self.0;
        let [lo_x, lo_y, hi_x, hi_y] = other.0;
        lo_x <= x1 && hi_x >= x0 && lo_y <= y1 && hi_y >= y0
    }
}

/// Lattice indices of the grass squares: even numbers −20, −18, …, 18 on each axis.
pub(super) const GRASS_INDEX: [i32; 2] = [-20, 18];

/// The even lattice indices in [lo, hi] whose squares [i·D, (i+1)·D] can meet [min, max].
pub(super) fn grass_indices(min: f64, max: f64) -> impl Iterator<Item = i32> + Clone {
    let span = |v: f64| (v / GRASS_DIM).clamp(-1e6, 1e6);
    let first = floor_i32(span(min) - 1.0, GRASS_INDEX[0] - 2, GRASS_INDEX[1] + 2);
    let last = ceil_i32(span(max), GRASS_INDEX[0] - 2, GRASS_INDEX[1] + 2);
    let first = first.max(GRASS_INDEX[0]);
    // Round up to the lattice's parity (even indices only).
    let first = first + first.rem_euclid(2);
    (first..=last.min(GRASS_INDEX[1])).step_by(2)
}

/// The 20×20 grass squares of the lattice (§8.1) that can meet `view`, as world-space
/// quads, in the reference's order (x index outer, y inner; they never overlap, so the
/// order only matters for reproducibility).
pub(super) fn grass_squares(view: &WorldBox) -> impl Iterator<Item = [[f64; 2]; 4]> {
    let [x0, y0, x1, y1] = view.0;
    let ys = grass_indices(y0, y1);
    grass_indices(x0, x1)
        .flat_map(move |ix| ys.clone().map(move |iy| [ix, iy]))
        .map(|[ix, iy]| {
            let (x0, y0) = (GRASS_DIM * f64::from(ix), GRASS_DIM * f64::from(iy));
            let (x1, y1) = (x0 + GRASS_DIM, y0 + GRASS_DIM);
            [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
        })
}

/// The wheel-local tread stripe for rolling phase `phase`, or `None` when the stripe is on
/// the far side of the wheel (§8.3).
pub(super) fn tread_stripe(phase: f64) -> Option<[[f64; 2]; 4]> {
    let (a1, a2) = (phase, phase + 1.2);
    let (s1, s2) = (a1.sin(), a2.sin());
    if s1 > 0.0 && s2 > 0.0 {
        return None;
    }
    let visible = |s: f64, a: f64| if s > 0.0 { a.cos().signum() } else { a.cos() };
    let (c1, c2) = (visible(s1, a1), visible(s2, a2));
    let (hw, hr) = (WHEEL_W, WHEEL_R);
    Some([[-hw, hr * c1], [hw, hr * c1], [hw, hr * c2], [-hw, hr * c2]])
}

/// An axis-aligned rectangle in flipped surface coordinates (corners in any order).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Rect {
    pub(super) x0: f64,
    pub(super) y0: f64,
    pub(super) x1: f64,
    pub(super) y1: f64,
}

/// One indicator bar to draw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Bar {
    pub(super) rect: Rect,
    pub(super) colour: Colour,
}

/// Bar slot width (s) and height unit (h) of §8.4.
pub(super) const BAR_SLOT: f64 = 25.0;
pub(super) const BAR_UNIT: f64 = 20.0;

/// The bars of §8.4 that are visible for this car state, in the reference's order.
pub(super) fn indicator_bars(car: &CarView) -> impl Iterator<Item = Bar> {
    let vertical = |slot: f64, quantity: f64, value: f64, colour: Colour| {
        (quantity.abs() > BAR_THRESHOLD).then_some(Bar {
            rect: Rect {
                x0: slot * BAR_SLOT,
                y0: 4.0 * BAR_UNIT + BAR_TOP - value * BAR_UNIT,
                x1: (slot + 1.0) * BAR_SLOT,
                y1: 4.0 * BAR_UNIT + BAR_TOP,
            },
            colour,
        })
    };
    let horizontal = |slot: f64, quantity: f64, value: f64, colour: Colour| {
        (quantity.abs() > BAR_THRESHOLD).then_some(Bar {
            rect: Rect {
                x0: slot * BAR_SLOT,
                y0: BAR_TOP + BAR_UNIT,
                x1: (slot + value) * BAR_SLOT,
                y1: BAR_TOP + 3.0 * BAR_UNIT,
            },
            colour,
        })
    };
    let w = &car.wheels;
    let abs_front = [0.0, 0.0, 255.0];
    let abs_rear = [51.0, 0.0, 255.0];
    [
        vertical(5.0, car.speed, 0.02 * car.speed, [255.0; 3]),
        vertical(7.0, w[0].omega, 0.01 * w[0].omega, abs_front),
        vertical(8.0, w[1].omega, 0.01 * w[1].omega, abs_front),
        vertical(9.0, w[2].omega, 0.01 * w[2].omega, abs_rear),
        vertical(10.0, w[3].omega, 0.01 * w[3].omega, abs_rear),
        horizontal(
            20.0,
            car.steering_angle,
            -10.0 * car.steering_angle,
            [0.0, 255.0, 0.0],
        ),
        horizontal(
            30.0,
            car.angular_velocity,
            -0.8 * car.angular_velocity,
            [255.0, 0.0, 0.0],
        ),
    ]
    .into_iter()
    .flatten()
}
