//! Drawing the scene: the 96×96 RGB observation rasterised directly with area coverage
//! (spec §8.8), and larger frames (e.g. 600×400) for videos and pictures.
//!
//! The renderer knows nothing of physics: the env hands it a [`Scene`] each frame.
//!
//! How a frame is made. The reference draws on a 1000×800 surface and box-filters it down; we
//! map every polygon straight into output pixels (x·W/1000, y·H/800 of the flipped surface) and
//! estimate each pixel's area coverage. A pixel a polygon covers completely simply takes the
//! polygon's colour (a palette index), so flat areas are exact. A pixel an edge crosses keeps
//! 8 samples on an n-rooks pattern (one per eighth of the pixel in each direction), each a
//! palette index; later polygons overwrite the samples they cover, exactly as later draws
//! overwrite surface pixels in the reference. Storing samples rather than blended colours is
//! what keeps the seams between adjacent road tiles free of background bleed. At the end the
//! samples are averaged and every channel loses 2 levels, as pygame's smoothscale does (§8.6).

use std::cell::RefCell;

use thiserror::Error;

use super::constants::{
    CAR_SIZE, Colour, FRAME_BYTES, GRASS_DIM, HULL_COLOUR, HULL_POLYGONS_PX, PLAYFIELD, SCALE,
    STATE_H, STATE_W, TREAD_COLOUR, VIDEO_H, VIDEO_W, WHEEL_COLOUR, WHEEL_R, WHEEL_W, WINDOW_H,
    WINDOW_W, ZOOM,
};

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
    quad: [[f64; 2]; 4],
    /// The quad's bounding box, kept beside it: every frame tests each of the ~600
    /// polygons against the view, and four compares are all that test needs then.
    bounds: WorldBox,
    /// Current colour (tiles lose their stripe when touched).
    pub colour: Colour,
}

impl RoadPolygon {
    /// A polygon with world-space vertices `quad` drawn in `colour`.
    pub fn new(quad: [[f64; 2]; 4], colour: Colour) -> RoadPolygon {
        RoadPolygon {
            quad,
            bounds: WorldBox::around(&quad),
            colour,
        }
    }

    /// The four world-space vertices.
    pub fn quad(&self) -> &[[f64; 2]; 4] {
        &self.quad
    }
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

/// Why a frame could not be drawn.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum RenderError {
    /// The output buffer does not hold exactly one `width`×`height` RGB frame.
    #[error("output buffer holds {got} bytes, a {width}x{height} RGB frame needs {expected}")]
    BufferSize {
        /// Frame width in pixels.
        width: usize,
        /// Frame height in pixels.
        height: usize,
        /// Bytes needed (width·height·3).
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// A frame must have at least one pixel and at most 16384 on a side.
    #[error("frame size {width}x{height} is outside 1..=16384 on a side")]
    FrameSize {
        /// Requested width.
        width: usize,
        /// Requested height.
        height: usize,
    },
}

/// The largest frame side [`Renderer::new`] accepts (keeps pixel indices and buffers sane).
pub const MAX_FRAME_SIDE: usize = 16_384;

/// Zoom in surface pixels per world unit at simulated time `t` (§8.2): the camera starts at
/// 0.1·SCALE and reaches ZOOM·SCALE after one second.
pub fn zoom_at(t: f64) -> f64 {
    0.1 * SCALE * (1.0 - t).max(0.0) + ZOOM * SCALE * t.min(1.0)
}

/// A reusable rasteriser for one frame size. Holds every buffer it needs, so drawing a frame
/// allocates nothing.
#[derive(Clone, Debug)]
pub struct Renderer {
    width: usize,
    height: usize,
    /// Output pixels per surface pixel, horizontally and vertically.
    scale: [f64; 2],
    /// Output rows above the indicator bar (surface rows 0..700 after the flip).
    world_rows: usize,
    cover: Coverage,
    palette: Palette,
    score: ScoreCache,
}

impl Renderer {
    /// A renderer for `width`×`height` frames of the whole 1000×800 surface.
    pub fn new(width: usize, height: usize) -> Result<Renderer, RenderError> {
        if !(1..=MAX_FRAME_SIDE).contains(&width) || !(1..=MAX_FRAME_SIDE).contains(&height) {
            return Err(RenderError::FrameSize { width, height });
        }
        let scale = [width as f64 / WINDOW_W, height as f64 / WINDOW_H];
        let world_rows = ((BAR_TOP * scale[1]).ceil() as usize).min(height);
        Ok(Renderer {
            width,
            height,
            scale,
            world_rows,
            cover: Coverage::new(width, height),
            palette: Palette::default(),
            score: ScoreCache::default(),
        })
    }

    /// The 96×96 observation renderer.
    pub fn observation() -> Renderer {
        Renderer::new(STATE_W, STATE_H).expect("96x96 is a valid frame size")
    }

    /// The 600×400 `rgb_array` video renderer.
    pub fn video() -> Renderer {
        Renderer::new(VIDEO_W, VIDEO_H).expect("600x400 is a valid frame size")
    }

    /// Frame width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Frame height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes of one frame (width·height·3).
    pub fn frame_bytes(&self) -> usize {
        self.width * self.height * 3
    }

    /// Draws `scene` into `out` (H×W×3 RGB, row 0 at the top), which must hold exactly
    /// [`Renderer::frame_bytes`] bytes.
    pub fn render(&mut self, scene: &Scene<'_>, out: &mut [u8]) -> Result<(), RenderError> {
        if out.len() != self.frame_bytes() {
            return Err(RenderError::BufferSize {
                width: self.width,
                height: self.height,
                expected: self.frame_bytes(),
                got: out.len(),
            });
        }
        self.palette.clear();
        let black = self.palette.intern([0.0; 3]);
        self.cover.clear(black);
        self.draw_world(scene);
        self.draw_indicators(&scene.car, black);
        let mut text = [0u8; SCORE_TEXT_MAX];
        let len = format_score(scene.score, &mut text);
        let text = &text[..len];
        let area = self.score_area(len);
        let reusable = self.score_is_alone(&scene.car, &area);
        let cached = reusable && self.score.holds(text, &area);
        if !cached {
            self.draw_score(text);
        }
        self.cover.resolve(&self.palette, out);
        if cached {
            self.score.paste(out, self.width);
        } else if reusable {
            self.score.keep(text, area, out, self.width);
        }
        Ok(())
    }

    /// Output pixels the score readout of `len` characters can touch: its glyph cell
    /// widened by two surface pixels (vertex truncation moves a corner by < 1, the fill's
    /// growth by ½).
    fn score_area(&self, len: usize) -> PixelBox {
        let run = len as f64 * GLYPH_ADVANCE - (GLYPH_ADVANCE - GLYPH_W);
        let left = SCORE_CENTRE[0] - run / 2.0;
        let top = SCORE_CENTRE[1] - GLYPH_H / 2.0;
        self.pixel_box(Rect {
            x0: left,
            y0: top,
            x1: left + run,
            y1: top + GLYPH_H,
        })
    }

    /// The output pixels an axis-aligned rectangle (flipped surface coordinates) can touch.
    fn pixel_box(&self, rect: Rect) -> PixelBox {
        let [sx, sy] = self.scale;
        let (x0, x1) = (rect.x0.min(rect.x1) - 2.0, rect.x0.max(rect.x1) + 2.0);
        let (y0, y1) = (rect.y0.min(rect.y1) - 2.0, rect.y0.max(rect.y1) + 2.0);
        PixelBox {
            cols: floor_within(x0 * sx, 0, self.width)..ceil_within(x1 * sx, 0, self.width),
            rows: floor_within(y0 * sy, 0, self.height)..ceil_within(y1 * sy, 0, self.height),
        }
    }

    /// Whether the score's pixels depend on nothing but its text: it lies below the world,
    /// no bar reaches it, and every colour got its own palette slot. Then the pixels drawn
    /// for one frame are the pixels for every frame with the same text.
    fn score_is_alone(&self, car: &CarView, area: &PixelBox) -> bool {
        area.rows.start >= self.world_rows
            && self.palette.len < usize::from(EDGE)
            && indicator_bars(car).all(|bar| !self.pixel_box(bar.rect).meets(area))
    }

    /// Draws `scene` into a new buffer.
    pub fn render_to_vec(&mut self, scene: &Scene<'_>) -> Vec<u8> {
        let mut out = vec![0; self.frame_bytes()];
        self.render(scene, &mut out)
            .expect("the buffer was sized for this renderer");
        out
    }

    /// Background, grass, road and car, in the reference's order, clipped above the bar.
    /// Road polygons and grass squares outside the camera's view are skipped before any
    /// vertex is transformed: at full zoom only a few dozen of the ~400 of each are in view.
    fn draw_world(&mut self, scene: &Scene<'_>) {
        let camera = Camera::following(&scene.car.hull, zoom_at(scene.time));
        let view = camera.world_view();
        let rows = 0..self.world_rows;

        let p = PLAYFIELD;
        let field = [[-p, p], [p, p], [p, -p], [-p, -p]];
        let idx = self.palette.intern(scene.background);
        self.fill_world(&camera, &field, idx, rows.clone());

        let idx = self.palette.intern(scene.grass);
        for square in grass_squares(&view) {
            self.fill_world(&camera, &square, idx, rows.clone());
        }

        for poly in scene.road.iter().filter(|poly| view.meets(&poly.bounds)) {
            let idx = self.palette.intern(poly.colour);
            self.fill_world(&camera, &poly.quad, idx, rows.clone());
        }

        self.draw_car(&camera, &scene.car, rows);
    }

    /// Wheels 0..3 with their tread stripes, then the hull on top.
    fn draw_car(&mut self, camera: &Camera, car: &CarView, rows: std::ops::Range<usize>) {
        let wheel_idx = self.palette.intern(WHEEL_COLOUR);
        let tread_idx = self.palette.intern(TREAD_COLOUR);
        let (w, r) = (WHEEL_W, WHEEL_R);
        let wheel_box = [[-w, r], [w, r], [w, -r], [-w, -r]];
        for wheel in &car.wheels {
            let body = camera.then_body(&wheel.pose);
            self.fill_mapped(&body, &wheel_box, wheel_idx, rows.clone());
            if let Some(stripe) = tread_stripe(wheel.phase) {
                self.fill_mapped(&body, &stripe, tread_idx, rows.clone());
            }
        }
        let hull_idx = self.palette.intern(HULL_COLOUR);
        let body = camera.then_body(&car.hull);
        for part in HULL_POLYGONS_PX {
            let mut local = [[0.0; 2]; MAX_VERTICES];
            let n = part.len().min(MAX_VERTICES);
            for (dst, src) in local.iter_mut().zip(part.iter()) {
                *dst = [src[0] * CAR_SIZE, src[1] * CAR_SIZE];
            }
            self.fill_mapped(&body, &local[..n], hull_idx, rows.clone());
        }
    }

    /// The black strip and its bars (§8.4), in surface coordinates after the flip.
    fn draw_indicators(&mut self, car: &CarView, black: u8) {
        let all = 0..self.height;
        let strip = Rect {
            x0: 0.0,
            y0: BAR_TOP,
            x1: WINDOW_W,
            y1: WINDOW_H,
        };
        self.fill_rect(strip, black, all.clone());
        for bar in indicator_bars(car) {
            let idx = self.palette.intern(bar.colour);
            self.fill_rect(bar.rect, idx, all.clone());
        }
    }

    /// The running reward's text (see [`format_score`]) as bold seven-segment digits in
    /// the box of §8.5.
    fn draw_score(&mut self, text: &[u8]) {
        let white = self.palette.intern([255.0; 3]);
        let run = text.len() as f64 * GLYPH_ADVANCE - (GLYPH_ADVANCE - GLYPH_W);
        let left = SCORE_CENTRE[0] - run / 2.0;
        let top = SCORE_CENTRE[1] - GLYPH_H / 2.0;
        for (k, &ch) in text.iter().enumerate() {
            let x = left + k as f64 * GLYPH_ADVANCE;
            for seg in glyph_segments(ch) {
                let rect = Rect {
                    x0: x + seg.x0,
                    y0: top + seg.y0,
                    x1: x + seg.x1,
                    y1: top + seg.y1,
                };
                self.fill_rect(rect, white, 0..self.height);
            }
        }
    }

    /// Fills a world-space polygon, culled by its output-space bounding box.
    fn fill_world(
        &mut self,
        camera: &Camera,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
    ) {
        self.fill_mapped(&camera.affine, points, idx, rows);
    }

    /// Maps a polygon of up to [`MAX_VERTICES`] points onto the surface and fills it.
    fn fill_mapped(
        &mut self,
        map: &Affine,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
    ) {
        let mut mapped = [[0.0; 2]; MAX_VERTICES];
        let n = points.len().min(MAX_VERTICES);
        for (dst, &src) in mapped.iter_mut().zip(points) {
            *dst = self.snap_unflipped(map.apply(src));
        }
        self.cover.fill_convex(&mapped[..n], idx, rows, self.grow());
    }

    /// Fills an axis-aligned rectangle given in flipped surface coordinates.
    fn fill_rect(&mut self, rect: Rect, idx: u8, rows: std::ops::Range<usize>) {
        let corners = [
            [rect.x0, rect.y0],
            [rect.x1, rect.y0],
            [rect.x1, rect.y1],
            [rect.x0, rect.y1],
        ];
        let quad = corners.map(|p| self.snap_flipped(p));
        self.cover.fill_convex(&quad, idx, rows, self.grow());
    }

    /// Where the reference puts a vertex at surface point `p` (before the flip), in output
    /// pixels. SDL truncates vertices to whole pixels and fills every pixel whose centre
    /// the integer polygon touches, boundary included; so the polygon we fill has its
    /// vertices at those pixel centres and is grown by half a surface pixel ([`Self::grow`]).
    fn snap_unflipped(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        let [sx, sy] = self.scale;
        [(trunc(x) + 0.5) * sx, (WINDOW_H - trunc(y) - 0.5) * sy]
    }

    /// [`Self::snap_unflipped`] for a point given after the flip (the bar and the score).
    fn snap_flipped(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        let [sx, sy] = self.scale;
        [(trunc(x) + 0.5) * sx, (trunc(y) + 0.5) * sy]
    }

    /// Half a surface pixel, in output pixels.
    fn grow(&self) -> [f64; 2] {
        [0.5 * self.scale[0], 0.5 * self.scale[1]]
    }
}

thread_local! {
    static OBSERVATION: RefCell<Renderer> = RefCell::new(Renderer::observation());
}

/// Draws the 96×96 observation into `out` (H×W×3, row 0 at the top).
///
/// Uses a per-thread [`Renderer`], so it allocates only on a thread's first call. `out` must
/// hold [`FRAME_BYTES`] bytes; a buffer of any other length is left untouched (use
/// [`Renderer::render`] to get that reported as an error).
pub fn render_observation(scene: &Scene<'_>, out: &mut [u8]) {
    if out.len() != FRAME_BYTES {
        return;
    }
    OBSERVATION.with(|renderer| {
        let _ = renderer.borrow_mut().render(scene, out);
    });
}

/// Draws a `width`×`height` RGB frame of the same view (the whole 1000×800 surface scaled),
/// for videos and pictures. A size outside 1..=16384 on a side gives an empty vector.
///
/// Builds a fresh [`Renderer`] each call; keep one instead when drawing many frames.
pub fn render_frame(scene: &Scene<'_>, width: usize, height: usize) -> Vec<u8> {
    match Renderer::new(width, height) {
        Ok(mut renderer) => renderer.render_to_vec(scene),
        Err(_) => Vec::new(),
    }
}

// ---------------------------------------------------------------------------------------
// Geometry: the camera and the shapes drawn in surface coordinates
// ---------------------------------------------------------------------------------------

/// Top of the indicator strip in surface rows (after the flip).
const BAR_TOP: f64 = 700.0;
/// Where the car sits on the surface before the flip.
const CAR_SURFACE: [f64; 2] = [WINDOW_W / 2.0, WINDOW_H / 4.0];
/// Below this magnitude a bar is not drawn, as the reference.
const BAR_THRESHOLD: f64 = 1e-4;
/// Surface pixels a polygon may reach past its exact outline: vertex truncation (< 1) plus
/// the half-pixel growth of every fill, with room to spare.
const VIEW_MARGIN: f64 = 4.0;
/// Most vertices of any polygon we draw (the hull's cabin has 8).
const MAX_VERTICES: usize = 8;

/// An affine map `p ↦ M·p + t` from a body or the world onto the surface.
#[derive(Clone, Copy, Debug)]
struct Affine {
    m: [f64; 4],
    t: [f64; 2],
}

impl Affine {
    fn apply(&self, [x, y]: [f64; 2]) -> [f64; 2] {
        [
            self.m[0] * x + self.m[1] * y + self.t[0],
            self.m[2] * x + self.m[3] * y + self.t[1],
        ]
    }
}

/// World → the reference's surface before its vertical flip (§8.2): rotate by −hull.angle
/// about the hull, zoom, put the hull at (500, 200).
#[derive(Clone, Copy, Debug)]
struct Camera {
    affine: Affine,
}

impl Camera {
    fn following(hull: &Pose, zoom: f64) -> Camera {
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
    fn world_view(&self) -> WorldBox {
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
    fn then_body(&self, pose: &Pose) -> Affine {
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
struct WorldBox([f64; 4]);

impl WorldBox {
    /// The bounding box of `quad`.
    fn around(quad: &[[f64; 2]; 4]) -> WorldBox {
        WorldBox(super::tiles::bounds_of(quad))
    }

    /// Whether the two boxes share a point.
    fn meets(&self, other: &WorldBox) -> bool {
        let [x0, y0, x1, y1] = self.0;
        let [lo_x, lo_y, hi_x, hi_y] = other.0;
        lo_x <= x1 && hi_x >= x0 && lo_y <= y1 && hi_y >= y0
    }
}

/// Lattice indices of the grass squares: even numbers −20, −18, …, 18 on each axis.
const GRASS_INDEX: [i32; 2] = [-20, 18];

/// The even lattice indices in [lo, hi] whose squares [i·D, (i+1)·D] can meet [min, max].
fn grass_indices(min: f64, max: f64) -> impl Iterator<Item = i32> + Clone {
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
fn grass_squares(view: &WorldBox) -> impl Iterator<Item = [[f64; 2]; 4]> {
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
fn tread_stripe(phase: f64) -> Option<[[f64; 2]; 4]> {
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
struct Rect {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

/// One indicator bar to draw.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Bar {
    rect: Rect,
    colour: Colour,
}

/// Bar slot width (s) and height unit (h) of §8.4.
const BAR_SLOT: f64 = 25.0;
const BAR_UNIT: f64 = 20.0;

/// The bars of §8.4 that are visible for this car state, in the reference's order.
fn indicator_bars(car: &CarView) -> impl Iterator<Item = Bar> {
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

// ---------------------------------------------------------------------------------------
// The score readout: our own bold seven-segment digits
// ---------------------------------------------------------------------------------------

/// Centre of the score box on the flipped surface.
const SCORE_CENTRE: [f64; 2] = [60.0, 750.0];
/// Glyph cell in surface pixels: ~30 px cap height and a 24 px advance, like FreeSans Bold 42.
const GLYPH_W: f64 = 20.0;
const GLYPH_H: f64 = 30.0;
const GLYPH_ADVANCE: f64 = 24.0;
const STROKE: f64 = 6.0;
/// Longest score text we draw; larger magnitudes are clamped to it.
const SCORE_TEXT_MAX: usize = 8;

/// Segments a–g of a seven-segment cell, as rectangles relative to the glyph's top-left.
const SEGMENTS: [Rect; 7] = {
    let (w, h, s, mid) = (GLYPH_W, GLYPH_H, STROKE, GLYPH_H / 2.0);
    [
        Rect {
            x0: 0.0,
            y0: 0.0,
            x1: w,
            y1: s,
        }, // a: top
        Rect {
            x0: w - s,
            y0: 0.0,
            x1: w,
            y1: mid,
        }, // b: upper right
        Rect {
            x0: w - s,
            y0: mid,
            x1: w,
            y1: h,
        }, // c: lower right
        Rect {
            x0: 0.0,
            y0: h - s,
            x1: w,
            y1: h,
        }, // d: bottom
        Rect {
            x0: 0.0,
            y0: mid,
            x1: s,
            y1: h,
        }, // e: lower left
        Rect {
            x0: 0.0,
            y0: 0.0,
            x1: s,
            y1: mid,
        }, // f: upper left
        Rect {
            x0: 0.0,
            y0: mid - s / 2.0,
            x1: w,
            y1: mid + s / 2.0,
        }, // g: middle
    ]
};

/// Which segments (bit n = segment a+n) light up for a character; unknown ones are blank.
fn glyph_bits(ch: u8) -> u8 {
    match ch {
        b'0' => 0b011_1111,
        b'1' => 0b000_0110,
        b'2' => 0b101_1011,
        b'3' => 0b100_1111,
        b'4' => 0b110_0110,
        b'5' => 0b110_1101,
        b'6' => 0b111_1101,
        b'7' => 0b000_0111,
        b'8' => 0b111_1111,
        b'9' => 0b110_1111,
        b'-' => 0b100_0000,
        _ => 0,
    }
}

fn glyph_segments(ch: u8) -> impl Iterator<Item = Rect> {
    let bits = glyph_bits(ch);
    SEGMENTS
        .into_iter()
        .enumerate()
        .filter(move |(n, _)| bits & (1 << n) != 0)
        .map(|(_, seg)| seg)
}

/// Formats the score as Gymnasium 1.4.0 does (`f"{reward:04.0f}"`: rounded half to even,
/// zero-padded to 4 characters, sign kept on negative zero) into `buf` without allocating;
/// returns the length. Non-finite scores show as zeros; huge ones are clamped.
fn format_score(score: f64, buf: &mut [u8; SCORE_TEXT_MAX]) -> usize {
    let score = if score.is_finite() { score } else { 0.0 };
    let negative = score.is_sign_negative();
    let max_digits = SCORE_TEXT_MAX - usize::from(negative);
    let limit = 10f64.powi(max_digits as i32) - 1.0;
    let mut magnitude = score.abs().round_ties_even().min(limit) as u64;
    let min_digits = 4 - usize::from(negative);
    let mut digits = [0u8; SCORE_TEXT_MAX];
    let mut n = 0;
    while n < min_digits || magnitude > 0 {
        digits[n] = b'0' + (magnitude % 10) as u8;
        magnitude /= 10;
        n += 1;
    }
    let mut len = 0;
    if negative {
        buf[0] = b'-';
        len = 1;
    }
    for &d in digits[..n].iter().rev() {
        buf[len] = d;
        len += 1;
    }
    len
}

/// A block of output pixels: `rows` × `cols`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
struct PixelBox {
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
}

impl PixelBox {
    fn meets(&self, other: &PixelBox) -> bool {
        let overlap = |a: &std::ops::Range<usize>, b: &std::ops::Range<usize>| {
            a.start < b.end && b.start < a.end
        };
        overlap(&self.rows, &other.rows) && overlap(&self.cols, &other.cols)
    }

    /// Byte ranges of the box's rows in a `width`-pixel RGB frame.
    fn row_bytes(&self, width: usize) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        self.rows
            .clone()
            .map(move |r| 3 * (r * width + self.cols.start)..3 * (r * width + self.cols.end))
    }
}

/// The finished RGB pixels of the last score readout drawn on its own (see
/// [`Renderer::score_is_alone`]). The score changes a few times a second of play while
/// the frame is redrawn every step, so most frames paste these instead of filling ~20
/// glyph segments.
#[derive(Clone, Debug, Default)]
struct ScoreCache {
    text: [u8; SCORE_TEXT_MAX],
    len: usize,
    area: PixelBox,
    rgb: Vec<u8>,
}

impl ScoreCache {
    /// Whether the cache holds the readout of `text` over `area`.
    fn holds(&self, text: &[u8], area: &PixelBox) -> bool {
        self.len > 0 && self.text[..self.len] == *text && self.area == *area
    }

    /// Copies the cached pixels into the frame.
    fn paste(&self, out: &mut [u8], width: usize) {
        let mut from = 0;
        for bytes in self.area.row_bytes(width) {
            let n = bytes.len();
            out[bytes].copy_from_slice(&self.rgb[from..from + n]);
            from += n;
        }
    }

    /// Remembers the frame's pixels of `area` as the readout of `text`.
    fn keep(&mut self, text: &[u8], area: PixelBox, out: &[u8], width: usize) {
        self.rgb.clear();
        for bytes in area.row_bytes(width) {
            self.rgb.extend_from_slice(&out[bytes]);
        }
        self.text[..text.len()].copy_from_slice(text);
        self.len = text.len();
        self.area = area;
    }
}

// ---------------------------------------------------------------------------------------
// Colours
// ---------------------------------------------------------------------------------------

/// Marks a pixel whose colour lives in its samples; palette indices stay below it.
const EDGE: u8 = u8::MAX;

/// The frame's colours, each truncated to integers as the reference draws them. Fixed-size
/// tables indexed by a `u8` need no bounds checks in the resolve loop.
#[derive(Clone, Debug)]
struct Palette {
    len: usize,
    /// Colour as drawn on the surface, one channel per 16-bit lane (r | g << 16 | b << 32),
    /// so the samples of a pixel sum with one add each.
    packed: [u64; 256],
    /// Colour after the smoothscale bias, for pixels covered by one colour; the fourth byte
    /// is padding so that a pixel is written with one 4-byte store.
    biased: [[u8; 4]; 256],
}

impl Default for Palette {
    fn default() -> Palette {
        Palette {
            len: 0,
            packed: [0; 256],
            biased: [[0; 4]; 256],
        }
    }
}

impl Palette {
    fn clear(&mut self) {
        self.len = 0;
    }

    /// The index of `colour`, added if new. A frame has a handful of colours; should a scene
    /// bring more than 255, the extra ones share the last slot rather than fail.
    fn intern(&mut self, colour: Colour) -> u8 {
        let raw = colour.map(|c| u64::from(c as u8));
        let packed = raw[0] | raw[1] << 16 | raw[2] << 32;
        if let Some(i) = self.packed[..self.len].iter().position(|&p| p == packed) {
            return i as u8;
        }
        if self.len == usize::from(EDGE) {
            return EDGE - 1;
        }
        self.packed[self.len] = packed;
        let [r, g, b] = raw.map(|v| bias(v as u16));
        self.biased[self.len] = [r, g, b, 0];
        self.len += 1;
        (self.len - 1) as u8
    }
}

/// pygame's smoothscale makes every flat channel value v into max(v − 2, 0) (§8.6).
fn bias(v: u16) -> u8 {
    v.saturating_sub(2).min(255) as u8
}

// ---------------------------------------------------------------------------------------
// Coverage: flat pixels and 16-sample edge pixels
// ---------------------------------------------------------------------------------------

/// Samples per pixel, one per sub-row.
const SAMPLES: usize = 8;

/// The palette indices of a pixel's samples, one byte each.
type Samples = u64;
/// One bit per sample of a pixel.
type Mask = u8;

/// Horizontal sample offset of sub-row `s`: the rank-1 lattice (s, 3s mod 8), an n-rooks
/// pattern that resolves near-horizontal and near-vertical edges (most of ours) in 9 levels.
/// Eight samples instead of sixteen halve the per-row work; docs/FRAMES.md has what that
/// costs in agreement with the reference.
const SAMPLE_X: [f64; SAMPLES] = {
    let mut x = [0.0; SAMPLES];
    let mut s = 0;
    while s < SAMPLES {
        x[s] = ((3 * s) % SAMPLES) as f64 / SAMPLES as f64 + 0.5 / SAMPLES as f64;
        s += 1;
    }
    x
};

/// Byte masks for a sample mask: bit n set → byte n is 0xFF.
const BYTE_MASK: [Samples; 256] = {
    let mut t = [0; 256];
    let mut m = 0;
    while m < 256 {
        let mut n = 0;
        while n < 8 {
            if m & (1 << n) != 0 {
                t[m] |= 0xFF << (8 * n);
            }
            n += 1;
        }
        m += 1;
    }
    t
};

fn splat(idx: u8) -> Samples {
    Samples::from(idx) * (Samples::MAX / 255)
}

fn expand(mask: Mask) -> Samples {
    BYTE_MASK[usize::from(mask)]
}

/// Per-pixel coverage state of one frame.
#[derive(Clone, Debug)]
struct Coverage {
    width: usize,
    height: usize,
    /// Palette index of a pixel one colour covers completely, or [`EDGE`].
    flat: Vec<u8>,
    /// The sample indices (one byte each) of [`EDGE`] pixels; stale elsewhere.
    samples: Vec<Samples>,
    /// Every pixel that became [`EDGE`] this frame (some may be flat again since).
    edge_pixels: Vec<usize>,
}

/// Horizontal sample offsets as f32, the precision the per-row work runs in (a sixteenth
/// of a pixel is exact in f32 for frames up to 2^19 pixels wide).
const SAMPLE_X32: [f32; SAMPLES] = {
    let mut x = [0.0; SAMPLES];
    let mut s = 0;
    while s < SAMPLES {
        x[s] = SAMPLE_X[s] as f32;
        s += 1;
    }
    x
};

/// The nearest and farthest sample offsets from a pixel's left edge.
const SAMPLE_X_MIN: f32 = 0.5 / SAMPLES as f32;
const SAMPLE_X_MAX: f32 = 1.0 - SAMPLE_X_MIN;

/// Which of pixel `c`'s samples lie inside the sub-row spans `[left[s], right[s]]`.
#[inline(always)]
fn sample_mask(left: [f32; SAMPLES], right: [f32; SAMPLES], c: i32) -> Mask {
    let base = c as f32;
    let inside: [bool; SAMPLES] = std::array::from_fn(|s| {
        let x = base + SAMPLE_X32[s];
        (left[s] <= x) & (x <= right[s])
    });
    inside
        .iter()
        .enumerate()
        .fold(0, |mask, (s, &inside)| mask | (Mask::from(inside) << s))
}

/// `op` folded over the lanes pairwise (halves, then quarters), which vectorises where a
/// running fold would not: min and max give the same result in any order.
#[inline(always)]
fn reduce(lanes: [f32; SAMPLES], op: fn(f32, f32) -> f32) -> f32 {
    let quad: [f32; 4] = std::array::from_fn(|i| op(lanes[i], lanes[i + 4]));
    let pair: [f32; 2] = std::array::from_fn(|i| op(quad[i], quad[i + 2]));
    op(pair[0], pair[1])
}

/// One polygon edge as the per-row sampler reads it. Sample lines are counted in sub-rows:
/// sub-row k's line is at y = (k + ½)/[`SAMPLES`], and the edge owns the lines with
/// `top ≤ k + ½ < bottom` (its y extent scaled by [`SAMPLES`]), so a vertex on a line is
/// counted once.
#[derive(Clone, Copy, Debug)]
struct Edge {
    top: f64,
    bottom: f64,
    /// The edge's line: x = x0 + (y − y0)·slope.
    x0: f64,
    y0: f64,
    slope: f64,
}

impl Edge {
    /// Edge p→q, or `None` when it is horizontal (it owns no sample line).
    fn between(p: [f64; 2], q: [f64; 2]) -> Option<Edge> {
        let (top, bottom) = if p[1] <= q[1] { (p, q) } else { (q, p) };
        (top[1] != bottom[1]).then(|| Edge {
            top: top[1] * SAMPLES as f64,
            bottom: bottom[1] * SAMPLES as f64,
            x0: top[0],
            y0: top[1],
            slope: (bottom[0] - top[0]) / (bottom[1] - top[1]),
        })
    }
}

/// A run of sub-rows above or below a grown polygon that takes the x range of its top or
/// bottom vertices (in sub-row units as [`Edge`]).
#[derive(Clone, Copy, Debug)]
struct Cap {
    top: f64,
    bottom: f64,
    x: [f64; 2],
}

/// Lane values of one pixel row's sub-row lines: k + ½ for its [`SAMPLES`] sub-rows k.
#[inline(always)]
fn sub_row_lines(r: usize) -> [f64; SAMPLES] {
    // One integer conversion and exact additions (small integers plus ½ are exact in f64).
    let first = (r * SAMPLES) as f64;
    std::array::from_fn(|s| first + (s as f64 + 0.5))
}

/// Whether any of the lines in `lines` (ascending) falls in [top, bottom).
#[inline(always)]
fn meets_lines(lines: &[f64; SAMPLES], top: f64, bottom: f64) -> bool {
    top <= lines[SAMPLES - 1] && lines[0] < bottom
}

/// One pixel row's sub-row spans, grown, and the columns they reach.
#[derive(Clone, Copy, Debug)]
struct RowSpans {
    left: [f32; SAMPLES],
    right: [f32; SAMPLES],
    /// The first and last column that can hold an inside sample, and the first and last
    /// whose samples all are inside, clamped to the frame (`[0, w]`, `[−1, w − 1]`).
    columns: [i32; 4],
}

/// [`RowSpans::columns`] from the span extremes, for a frame `width` pixels wide.
#[inline(always)]
fn span_columns(
    [left_min, left_max]: [f32; 2],
    [right_min, right_max]: [f32; 2],
    width: i32,
) -> [i32; 4] {
    [
        ceil_i32(f64::from(left_min - SAMPLE_X_MAX), 0, width),
        floor_i32(f64::from(right_max - SAMPLE_X_MIN), -1, width - 1),
        ceil_i32(f64::from(left_max - SAMPLE_X_MIN), 0, width),
        floor_i32(f64::from(right_min - SAMPLE_X_MAX), -1, width - 1),
    ]
}

/// The leftmost and rightmost crossing of each of row `r`'s sub-row lines with `edges` and
/// `caps` (±∞ where nothing crosses), widened by `grow` on each side. Every lane is
/// computed and the unowned ones masked out, so the loops run as straight vector code, a
/// row at a time; edges and caps that own none of the row's lines are skipped. The lanes
/// stay f64 until the end: rounding to f32 is monotonic, so the extremes round to the same
/// values as the rounded crossings would, and one lane type keeps the loops in whole vectors.
#[inline(always)]
fn row_spans(r: usize, edges: &[Edge], caps: &[Cap], band: &RowBand) -> RowSpans {
    let lines = sub_row_lines(r);
    let mut left = [f64::INFINITY; SAMPLES];
    let mut right = [f64::NEG_INFINITY; SAMPLES];
    // Selects and non-short-circuit `&` keep the lane loops free of branches.
    let mut cross = |top: f64, bottom: f64, x: [f64; SAMPLES], x_right: [f64; SAMPLES]| {
        for s in 0..SAMPLES {
            let owned = (top <= lines[s]) & (lines[s] < bottom);
            left[s] = lesser(left[s], if owned { x[s] } else { f64::INFINITY });
            right[s] = greater(right[s], if owned { x_right[s] } else { f64::NEG_INFINITY });
        }
    };
    for e in edges
        .iter()
        .filter(|e| meets_lines(&lines, e.top, e.bottom))
    {
        let x = std::array::from_fn(|s| e.x0 + (lines[s] / SAMPLES as f64 - e.y0) * e.slope);
        cross(e.top, e.bottom, x, x);
    }
    for c in caps.iter().filter(|c| meets_lines(&lines, c.top, c.bottom)) {
        cross(c.top, c.bottom, [c.x[0]; SAMPLES], [c.x[1]; SAMPLES]);
    }
    let left = left.map(|x| x as f32 - band.grow);
    let right = right.map(|x| x as f32 + band.grow);
    let columns = span_columns(
        [reduce(left, lesser), reduce(left, greater)],
        [reduce(right, lesser), reduce(right, greater)],
        band.width,
    );
    RowSpans {
        left,
        right,
        columns,
    }
}

/// Which kernels a fill or resolve runs: the fastest this CPU has, or the portable ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernels {
    Fastest,
    #[cfg_attr(not(test), allow(dead_code))]
    Portable,
}

/// `run.fill(idx)` for the flat run of one polygon row. Runs of up to 96 bytes (any run of
/// the observation) are written with a few fixed-size, possibly overlapping stores that
/// compile inline (no `memset` call, which in the AVX2 frame also costs a `vzeroupper` and
/// register spills around it); longer runs (video frames) call `fill`.
#[inline(always)]
fn fill_run(run: &mut [u8], idx: u8) {
    let n = run.len();
    let v = [idx; 32];
    match n {
        97.. => run.fill(idx),
        32.. => {
            run[..32].copy_from_slice(&v);
            if n > 64 {
                run[32..64].copy_from_slice(&v);
            }
            run[n - 32..].copy_from_slice(&v);
        }
        16.. => {
            run[..16].copy_from_slice(&v[..16]);
            run[n - 16..].copy_from_slice(&v[..16]);
        }
        8.. => {
            run[..8].copy_from_slice(&v[..8]);
            run[n - 8..].copy_from_slice(&v[..8]);
        }
        4.. => {
            run[..4].copy_from_slice(&v[..4]);
            run[n - 4..].copy_from_slice(&v[..4]);
        }
        // A loop here would become a `memset` call again.
        3 => run.copy_from_slice(&v[..3]),
        2 => run.copy_from_slice(&v[..2]),
        1 => run[0] = idx,
        _ => {}
    }
}

/// The pixel rows one polygon covers, its palette index and its horizontal growth, and
/// the frame width.
struct RowBand {
    rows: std::ops::Range<usize>,
    idx: u8,
    grow: f32,
    width: i32,
}

/// [`row_spans`] and [`sample_mask`] written with AVX2 intrinsics: the same operations in
/// the same order (no FMA), so the same bits, in a few vector instructions per edge.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{
        Cap, Edge, Mask, Palette, RowBand, RowSpans, SAMPLE_X32, SAMPLES, Samples, meets_lines,
        sub_row_lines,
    };
    use std::arch::x86_64::*;

    /// Half a row's sub-row lanes.
    const HALF: usize = SAMPLES / 2;

    /// Where each of the half-row lanes `lines` owned by [top, bottom) gets `x_left` and
    /// `x_right` folded into `left` (min) and `right` (max).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn cross(
        lines: __m256d,
        [top, bottom]: [f64; 2],
        [x_left, x_right]: [__m256d; 2],
        [left, right]: &mut [__m256d; 2],
    ) {
        let owned = _mm256_and_pd(
            _mm256_cmp_pd::<_CMP_LE_OQ>(_mm256_set1_pd(top), lines),
            _mm256_cmp_pd::<_CMP_LT_OQ>(lines, _mm256_set1_pd(bottom)),
        );
        *left = _mm256_blendv_pd(*left, _mm256_min_pd(x_left, *left), owned);
        *right = _mm256_blendv_pd(*right, _mm256_max_pd(x_right, *right), owned);
    }

    /// [`super::row_spans`] for row `r`, its lanes in two halves of four.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn row_spans(r: usize, edges: &[Edge], caps: &[Cap], band: &RowBand) -> RowSpans {
        let lines = sub_row_lines(r);
        // SAFETY: `lines` holds 2·HALF values.
        let l = unsafe {
            [
                _mm256_loadu_pd(lines.as_ptr()),
                _mm256_loadu_pd(lines.as_ptr().add(HALF)),
            ]
        };
        let eighth = _mm256_set1_pd(1.0 / SAMPLES as f64);
        let y = l.map(|l| _mm256_mul_pd(l, eighth));
        let mut spans = [[
            _mm256_set1_pd(f64::INFINITY),
            _mm256_set1_pd(f64::NEG_INFINITY),
        ]; 2];
        for e in edges
            .iter()
            .filter(|e| meets_lines(&lines, e.top, e.bottom))
        {
            let (x0, y0, slope) = (
                _mm256_set1_pd(e.x0),
                _mm256_set1_pd(e.y0),
                _mm256_set1_pd(e.slope),
            );
            for h in 0..2 {
                let x = _mm256_add_pd(x0, _mm256_mul_pd(_mm256_sub_pd(y[h], y0), slope));
                cross(l[h], [e.top, e.bottom], [x, x], &mut spans[h]);
            }
        }
        for c in caps.iter().filter(|c| meets_lines(&lines, c.top, c.bottom)) {
            let x = [_mm256_set1_pd(c.x[0]), _mm256_set1_pd(c.x[1])];
            for h in 0..2 {
                cross(l[h], [c.top, c.bottom], x, &mut spans[h]);
            }
        }
        let grow = _mm_set1_ps(band.grow);
        let left = spans.map(|[l, _]| _mm_sub_ps(_mm256_cvtpd_ps(l), grow));
        let right = spans.map(|[_, r]| _mm_add_ps(_mm256_cvtpd_ps(r), grow));
        let extremes = [
            horizontal(_mm_min_ps(left[0], left[1]), _mm_min_ps),
            horizontal(_mm_max_ps(right[0], right[1]), _mm_max_ps),
            horizontal(_mm_max_ps(left[0], left[1]), _mm_max_ps),
            horizontal(_mm_min_ps(right[0], right[1]), _mm_min_ps),
        ];
        let mut out = RowSpans {
            left: [0.0; SAMPLES],
            right: [0.0; SAMPLES],
            columns: columns(extremes, band.width),
        };
        // SAFETY: each array holds 2·HALF f32s.
        unsafe {
            for h in 0..2 {
                _mm_storeu_ps(out.left.as_mut_ptr().add(h * HALF), left[h]);
                _mm_storeu_ps(out.right.as_mut_ptr().add(h * HALF), right[h]);
            }
        }
        out
    }

    /// [`super::span_columns`] of the extremes (left min, right max, left max, right min)
    /// in one vector: ceil, floor, ceil, floor of the sample-offset shifted values, then the
    /// clamps. Rounding in f32 gives the integers rounding in f64 would, and clamping
    /// before or after rounding to integer bounds is the same.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn columns([left_min, right_max, left_max, right_min]: [f32; 4], width: i32) -> [i32; 4] {
        use super::{SAMPLE_X_MAX, SAMPLE_X_MIN};
        let v = _mm_sub_ps(
            _mm_setr_ps(left_min, right_max, left_max, right_min),
            _mm_setr_ps(SAMPLE_X_MAX, SAMPLE_X_MIN, SAMPLE_X_MIN, SAMPLE_X_MAX),
        );
        let up = _mm_round_ps::<{ _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC }>(v);
        let down = _mm_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(v);
        let rounded = _mm_blend_ps::<0b1010>(up, down);
        let w = width as f32;
        let clamped = _mm_max_ps(
            _mm_min_ps(rounded, _mm_setr_ps(w, w - 1.0, w, w - 1.0)),
            _mm_setr_ps(0.0, -1.0, 0.0, -1.0),
        );
        let mut out = [0; 4];
        // SAFETY: `out` holds four i32s.
        unsafe { _mm_storeu_si128(out.as_mut_ptr().cast(), _mm_cvttps_epi32(clamped)) };
        out
    }

    /// `op` (min or max) over the four lanes of `v`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn horizontal(v: __m128, op: unsafe fn(__m128, __m128) -> __m128) -> f32 {
        // SAFETY: `op` is an SSE intrinsic, and SSE is part of AVX2.
        unsafe {
            let v = op(v, _mm_movehl_ps(v, v));
            _mm_cvtss_f32(op(v, _mm_shuffle_ps::<0b01>(v, v)))
        }
    }

    /// [`super::sample_mask`] for pixel `c`.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn sample_mask(left: [f32; SAMPLES], right: [f32; SAMPLES], c: i32) -> Mask {
        // SAFETY: the arrays hold SAMPLES (8) f32s, one AVX vector each.
        let (left, right, offsets) = unsafe {
            (
                _mm256_loadu_ps(left.as_ptr()),
                _mm256_loadu_ps(right.as_ptr()),
                _mm256_loadu_ps(SAMPLE_X32.as_ptr()),
            )
        };
        let x = _mm256_add_ps(_mm256_set1_ps(c as f32), offsets);
        let inside = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_LE_OQ>(left, x),
            _mm256_cmp_ps::<_CMP_LE_OQ>(x, right),
        );
        _mm256_movemask_ps(inside) as Mask
    }

    /// Palette entries [`flat_colours`] can look up: two 16-byte `pshufb` tables a channel.
    pub(super) const FLAT_COLOURS: usize = 32;

    /// Where byte `i` of output vector `k` (of a 16-pixel, 48-byte group) comes from in the
    /// plane of channel `c`: pixel (16k + i) / 3 if (16k + i) mod 3 = c, else nothing (0x80).
    const INTERLEAVE: [[[i8; 16]; 3]; 3] = {
        let mut t = [[[i8::MIN; 16]; 3]; 3];
        let mut k = 0;
        while k < 3 {
            let mut i = 0;
            while i < 16 {
                let j = 16 * k + i;
                t[k][j % 3][i] = (j / 3) as i8;
                i += 1;
            }
            k += 1;
        }
        t
    };

    /// [`super::flat_colours`] for the first whole groups of 16 pixels, which it returns the
    /// length of. Each channel's plane is two `pshufb` lookups (indices 0–15 and 16–31; the
    /// other half and [`super::EDGE`] give 0, which the edge pass overwrites), and the three
    /// planes are interleaved into RGB, three `pshufb`s per 16-byte store. `palette` must hold at
    /// most [`FLAT_COLOURS`] colours.
    #[target_feature(enable = "avx2")]
    pub(super) fn flat_colours(palette: &Palette, flat: &[u8], out: &mut [u8]) -> usize {
        debug_assert!(palette.len <= FLAT_COLOURS);
        let tables = channel_tables(|i| palette.biased[i]);
        // SAFETY: each pattern holds 16 bytes.
        let picks: [[__m128i; 3]; 3] = std::array::from_fn(|k| {
            std::array::from_fn(|c| unsafe { _mm_loadu_si128(INTERLEAVE[k][c].as_ptr().cast()) })
        });
        let groups = flat.len().min(out.len() / 3) / 16;
        for g in 0..groups {
            // SAFETY: group g's 16 indices and 48 output bytes are in bounds (`groups`).
            let idx = unsafe { _mm_loadu_si128(flat.as_ptr().add(16 * g).cast()) };
            let planes = look_up(&tables, idx);
            for (k, pick) in picks.iter().enumerate() {
                let rgb = _mm_or_si128(
                    _mm_or_si128(
                        _mm_shuffle_epi8(planes[0], pick[0]),
                        _mm_shuffle_epi8(planes[1], pick[1]),
                    ),
                    _mm_shuffle_epi8(planes[2], pick[2]),
                );
                // SAFETY: as above.
                unsafe { _mm_storeu_si128(out.as_mut_ptr().add(48 * g + 16 * k).cast(), rgb) };
            }
        }
        16 * groups
    }

    /// A channel's palette lookup: colours 0–15 and 16–31 as two `pshufb` tables.
    type ChannelTable = [__m128i; 2];

    /// The lookup tables of the three channels of `colour(i)` for palette slots 0–31.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn channel_tables(colour: impl Fn(usize) -> [u8; 4]) -> [ChannelTable; 3] {
        let colours: [[u8; 4]; FLAT_COLOURS] = std::array::from_fn(colour);
        std::array::from_fn(|c| {
            std::array::from_fn(|half| {
                let bytes: [u8; 16] = std::array::from_fn(|i| colours[16 * half + i][c]);
                // SAFETY: `bytes` holds 16 bytes.
                unsafe { _mm_loadu_si128(bytes.as_ptr().cast()) }
            })
        })
    }

    /// Each channel of the palette colours of the 16 indices in `idx` (0 for an index past
    /// 31, such as [`super::EDGE`]). Indices ≥ 16 saturate past 0x7F for the low table and
    /// indices < 16 wrap past it for the high one: a set top bit makes `pshufb` give 0.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn look_up(tables: &[ChannelTable; 3], idx: __m128i) -> [__m128i; 3] {
        let low = _mm_adds_epu8(idx, _mm_set1_epi8(0x70));
        let high = _mm_sub_epi8(idx, _mm_set1_epi8(16));
        std::array::from_fn(|c| {
            _mm_or_si128(
                _mm_shuffle_epi8(tables[c][0], low),
                _mm_shuffle_epi8(tables[c][1], high),
            )
        })
    }

    /// [`super::mean_colour`] for the edge pixels `pixels`, two at a time: their 16 sample
    /// indices looked up per channel, each pixel's 8 values summed with one `psadbw`, then
    /// rounded, divided and biased in the vector. `palette` must hold at most
    /// [`FLAT_COLOURS`] colours and every pixel of `pixels` must have an output pixel.
    #[target_feature(enable = "avx2")]
    pub(super) fn edge_colours(
        palette: &Palette,
        samples: &[Samples],
        mut pixels: impl Iterator<Item = usize>,
        out: &mut [u8],
    ) {
        debug_assert!(palette.len <= FLAT_COLOURS);
        let tables = channel_tables(|i| {
            let raw = palette.packed[i];
            [raw as u8, (raw >> 16) as u8, (raw >> 32) as u8, 0]
        });
        let (half, bias) = (_mm_set1_epi64x(SAMPLES as i64 / 2), _mm_set1_epi8(2));
        while let Some(first) = pixels.next() {
            let second = pixels.next();
            let pair = _mm_set_epi64x(
                samples[second.unwrap_or(first)] as i64,
                samples[first] as i64,
            );
            let [r, g, b] = look_up(&tables, pair).map(|plane| {
                let sum = _mm_sad_epu8(plane, _mm_setzero_si128());
                let mean = _mm_srli_epi64::<3>(_mm_add_epi64(sum, half));
                _mm_subs_epu8(mean, bias)
            });
            let rgb = _mm_or_si128(
                _mm_or_si128(r, _mm_slli_epi64::<8>(g)),
                _mm_slli_epi64::<16>(b),
            );
            let lanes = [_mm_cvtsi128_si64(rgb), _mm_extract_epi64::<1>(rgb)];
            for (i, lane) in std::iter::once(first).chain(second).zip(lanes) {
                out[3 * i..3 * i + 3].copy_from_slice(&lane.to_le_bytes()[..3]);
            }
        }
    }
}

impl Coverage {
    fn new(width: usize, height: usize) -> Coverage {
        Coverage {
            width,
            height,
            flat: vec![0; width * height],
            samples: vec![0; width * height],
            edge_pixels: Vec::new(),
        }
    }

    fn clear(&mut self, idx: u8) {
        self.flat.fill(idx);
        self.edge_pixels.clear();
    }

    /// Fills a convex polygon (output pixel coordinates, either winding) with palette index
    /// `idx`, touching only `rows`. `grow` widens it by that many output pixels on each side
    /// (x) and above and below (y), the way a scanline fill that includes its boundary
    /// pixels does: every row's span is widened horizontally, and the extreme rows take the
    /// span of the top or bottom vertices. Points past the first [`MAX_VERTICES`] are ignored.
    fn fill_convex(
        &mut self,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
        grow: [f64; 2],
    ) {
        self.fill_convex_with(points, idx, rows, grow, Kernels::Fastest);
    }

    /// [`Self::fill_convex`] with a choice of row kernels (the tests compare them).
    fn fill_convex_with(
        &mut self,
        points: &[[f64; 2]],
        idx: u8,
        rows: std::ops::Range<usize>,
        grow: [f64; 2],
        kernels: Kernels,
    ) {
        // Our polygons have at most MAX_VERTICES corners; the edges live on the stack.
        let points = &points[..points.len().min(MAX_VERTICES)];
        let Some(bounds) = Bounds::of(points) else {
            return;
        };
        let Some((r0, r1)) = self.visible_rows(&bounds, grow, rows) else {
            return;
        };
        // Only a polygon whose box spans every column can contain a whole band of rows;
        // the box test spares the ~20 cross products for all the others.
        let spans_width = bounds.x[0] <= 0.0 && bounds.x[1] >= self.width as f64;
        if spans_width && covers_rect(points, [self.width as f64, r0 as f64, r1 as f64]) {
            self.flat[r0 * self.width..r1 * self.width].fill(idx);
            return;
        }
        // Left uninitialised: zeroing the array costs a `memset` call per polygon.
        let mut slots = [std::mem::MaybeUninit::<Edge>::uninit(); MAX_VERTICES];
        let mut count = 0;
        for (i, &p) in points.iter().enumerate() {
            let q = points[(i + 1) % points.len()];
            if let Some(edge) = Edge::between(p, q) {
                slots[count].write(edge);
                count += 1;
            }
        }
        // SAFETY: the first `count` slots were written just above.
        let edges = unsafe { std::slice::from_raw_parts(slots.as_ptr().cast::<Edge>(), count) };
        let caps = bounds.caps(grow[1]);
        let caps = if grow[1] > 0.0 { &caps[..] } else { &[] };
        let gx = grow[0].max(0.0) as f32;
        let band = RowBand {
            rows: r0..r1,
            idx,
            grow: gx,
            width: self.width as i32,
        };
        self.cover_band(&band, edges, caps, kernels);
    }

    /// Covers the rows of `band` with the fastest row kernels that `kernels` allows here.
    fn cover_band(&mut self, band: &RowBand, edges: &[Edge], caps: &[Cap], kernels: Kernels) {
        #[cfg(target_arch = "x86_64")]
        if kernels == Kernels::Fastest && crate::simd::has_avx2() {
            // SAFETY: the CPU has AVX2, all `cover_rows_avx2` needs.
            return unsafe { self.cover_rows_avx2(band, edges, caps) };
        }
        self.cover_rows(band, edges, caps, row_spans, sample_mask);
    }

    /// Covers the rows of `band` with the polygon of `edges` and `caps`, `spans` and `mask`
    /// being the lane kernels ([`row_spans`] and [`sample_mask`] or their AVX2 forms,
    /// which give the same bits).
    #[inline(always)]
    fn cover_rows(
        &mut self,
        band: &RowBand,
        edges: &[Edge],
        caps: &[Cap],
        spans: impl Fn(usize, &[Edge], &[Cap], &RowBand) -> RowSpans,
        mask: impl Fn([f32; SAMPLES], [f32; SAMPLES], i32) -> Mask,
    ) {
        for r in band.rows.clone() {
            self.cover_row(r, spans(r, edges, caps, band), band.idx, &mask);
        }
    }

    /// [`Self::cover_rows`] with the AVX2 kernels, compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn cover_rows_avx2(&mut self, band: &RowBand, edges: &[Edge], caps: &[Cap]) {
        // Closures inherit the enclosing function's target features, so these calls are safe.
        self.cover_rows(
            band,
            edges,
            caps,
            |r, edges, caps, band| avx2::row_spans(r, edges, caps, band),
            |left, right, c| avx2::sample_mask(left, right, c),
        );
    }

    /// The pixel rows the (grown) polygon's bounding box meets within `rows`, or `None` when
    /// it is off the frame.
    fn visible_rows(
        &self,
        bounds: &Bounds,
        [gx, gy]: [f64; 2],
        rows: std::ops::Range<usize>,
    ) -> Option<(usize, usize)> {
        let ([xmin, xmax], [ymin, ymax]) = (bounds.x, bounds.y);
        let (ymin, ymax) = (ymin - gy, ymax + gy);
        let end = rows.end.min(self.height);
        if xmax + gx < 0.0 || xmin - gx >= self.width as f64 || ymax < rows.start as f64 {
            return None;
        }
        let r0 = floor_within(ymin, rows.start, end);
        let r1 = ceil_within(ymax, 0, end);
        (r0 < r1).then_some((r0, r1))
    }

    /// Applies one polygon to row `r`, given its sub-row spans: flat colour on the pixels
    /// every span covers whole, sample updates on the pixels a span ends in.
    #[inline(always)]
    fn cover_row(
        &mut self,
        r: usize,
        spans: RowSpans,
        idx: u8,
        mask: impl Fn([f32; SAMPLES], [f32; SAMPLES], i32) -> Mask,
    ) {
        let RowSpans {
            left,
            right,
            columns: [lo, hi, full_lo, full_hi],
        } = spans;
        let row = r * self.width;
        // The pixels a span ends in: one run when no pixel is covered whole, else the two
        // on either side of the flat run. One loop over both keeps it a single inlined body;
        // half-open ranges in an array, not a `Chain` of inclusive ones, keep its step cheap.
        let (left_end, right_start) = if full_lo > full_hi {
            (hi + 1, hi + 1)
        } else {
            fill_run(
                &mut self.flat[row + full_lo as usize..=row + full_hi as usize],
                idx,
            );
            (full_lo, full_hi + 1)
        };
        for ends in [lo..left_end, right_start..hi + 1] {
            for c in ends {
                self.cover_pixel(row + c as usize, mask(left, right, c), idx);
            }
        }
    }

    /// Overwrites the samples in `mask` of pixel `i` with `idx`.
    #[inline(always)]
    fn cover_pixel(&mut self, i: usize, mask: Mask, idx: u8) {
        match mask {
            0 => {}
            Mask::MAX => self.flat[i] = idx,
            _ => {
                let old = match self.flat[i] {
                    EDGE => self.samples[i],
                    flat => {
                        self.edge_pixels.push(i);
                        splat(flat)
                    }
                };
                let keep = expand(mask);
                self.samples[i] = (old & !keep) | (splat(idx) & keep);
                self.flat[i] = EDGE;
            }
        }
    }

    /// Writes the frame: flat pixels from the biased palette, then edge pixels as the
    /// rounded mean of their samples, biased the same way. The flat pass is branch-free:
    /// an edge pixel gets a stand-in that the second pass overwrites.
    fn resolve(&self, palette: &Palette, out: &mut [u8]) {
        self.resolve_with(palette, out, Kernels::Fastest);
    }

    /// [`Self::resolve`] with a choice of kernels (the tests compare them): with AVX2 and a
    /// palette its tables hold, the vector passes (the few pixels past the last whole group
    /// of 16 by the portable flat pass), else the portable passes.
    fn resolve_with(&self, palette: &Palette, out: &mut [u8], kernels: Kernels) {
        let n = self.flat.len().min(out.len() / 3);
        let (out, flat) = (&mut out[..3 * n], &self.flat[..n]);
        let edges = self.edge_pixels.iter().copied();
        let edges = edges.filter(|&i| i < n && flat[i] == EDGE);
        #[cfg(target_arch = "x86_64")]
        if kernels == Kernels::Fastest && vector_palette(palette) {
            // SAFETY: `vector_palette` found AVX2, all the two kernels need.
            let done = unsafe { avx2::flat_colours(palette, flat, out) };
            flat_colours(palette, &flat[done..], &mut out[3 * done..]);
            // SAFETY: as above.
            return unsafe { avx2::edge_colours(palette, &self.samples, edges, out) };
        }
        flat_colours(palette, flat, out);
        for i in edges {
            out[3 * i..3 * i + 3].copy_from_slice(&mean_colour(palette, self.samples[i])[..3]);
        }
    }
}

/// Whether the AVX2 resolve kernels can serve `palette` on this CPU (their lookup tables
/// hold [`avx2::FLAT_COLOURS`] colours).
#[cfg(target_arch = "x86_64")]
fn vector_palette(palette: &Palette) -> bool {
    palette.len <= avx2::FLAT_COLOURS && crate::simd::has_avx2()
}

/// The biased colour of each index in `flat`, written to `out` (3 bytes a pixel), four
/// pixels as an 8-byte and a 4-byte store.
fn flat_colours(palette: &Palette, flat: &[u8], out: &mut [u8]) {
    let mut pixels = out.chunks_exact_mut(12);
    let mut indices = flat.chunks_exact(4);
    let colour = |idx: u8| u64::from(u32::from_le_bytes(palette.biased[usize::from(idx)]));
    for (dst, quad) in (&mut pixels).zip(&mut indices) {
        let [a, b, c, d] = [quad[0], quad[1], quad[2], quad[3]].map(colour);
        let (low, high) = (a | b << 24 | c << 48, c >> 16 | d << 8);
        dst[..8].copy_from_slice(&low.to_le_bytes());
        dst[8..].copy_from_slice(&(high as u32).to_le_bytes());
    }
    for (dst, &idx) in pixels
        .into_remainder()
        .chunks_exact_mut(3)
        .zip(indices.remainder())
    {
        dst.copy_from_slice(&palette.biased[usize::from(idx)][..3]);
    }
}

// Span ends come from finite vertices (`Bounds::of` drops the rest) and ±∞ sentinels, never
// NaN, so a plain compare does; `f32::min`'s NaN handling costs several instructions in
// the per-sub-row loops, where a compare-and-select is one `minss`.

/// The smaller of two non-NaN values.
#[inline(always)]
fn lesser<T: PartialOrd>(a: T, b: T) -> T {
    if b < a { b } else { a }
}

/// The larger of two non-NaN values.
#[inline(always)]
fn greater<T: PartialOrd>(a: T, b: T) -> T {
    if b > a { b } else { a }
}

// The baseline x86-64 target has no rounding instruction, so f64::floor/ceil/trunc are
// library calls; these do the same with conversions, which matters in the per-row loops.

/// x rounded toward zero; non-finite and huge values pass through unchanged.
fn trunc(x: f64) -> f64 {
    if x.abs() < 4.0e15 { x as i64 as f64 } else { x }
}

/// ⌊x⌋ clamped to [lo, hi] (NaN gives lo or 0, whichever is in range).
#[inline(always)]
fn floor_i32(x: f64, lo: i32, hi: i32) -> i32 {
    let x = x.clamp(f64::from(lo), f64::from(hi));
    let t = x as i32;
    let t = if f64::from(t) > x { t - 1 } else { t };
    t.clamp(lo, hi)
}

/// ⌈x⌉ clamped to [lo, hi].
#[inline(always)]
fn ceil_i32(x: f64, lo: i32, hi: i32) -> i32 {
    let x = x.clamp(f64::from(lo), f64::from(hi));
    let t = x as i32;
    let t = if f64::from(t) < x { t + 1 } else { t };
    t.clamp(lo, hi)
}

/// ⌊x⌋ clamped to [lo, hi], for row and sub-row indices.
fn floor_within(x: f64, lo: usize, hi: usize) -> usize {
    let x = x.clamp(lo as f64, hi as f64);
    let t = x as usize;
    t.clamp(lo, hi)
}

/// ⌈x⌉ clamped to [lo, hi], for row and sub-row indices.
fn ceil_within(x: f64, lo: usize, hi: usize) -> usize {
    let x = x.clamp(lo as f64, hi as f64);
    let t = x as usize;
    let t = if (t as f64) < x { t + 1 } else { t };
    t.clamp(lo, hi)
}

/// Whether the convex polygon contains the whole band of rows `r0..r1` (all columns
/// `0..width`), given as `[width, r0, r1]`: then it is one flat fill (the playfield square at
/// full zoom, the indicator strip).
fn covers_rect(points: &[[f64; 2]], [width, r0, r1]: [f64; 3]) -> bool {
    let n = points.len();
    let twice_area: f64 = (0..n)
        .map(|i| {
            let (p, q) = (points[i], points[(i + 1) % n]);
            p[0] * q[1] - q[0] * p[1]
        })
        .sum();
    if n < 3 || twice_area == 0.0 {
        return false;
    }
    let corners = [[0.0, r0], [width, r0], [width, r1], [0.0, r1]];
    (0..n).all(|i| {
        let (p, q) = (points[i], points[(i + 1) % n]);
        corners.iter().all(|c| {
            let cross = (q[0] - p[0]) * (c[1] - p[1]) - (q[1] - p[1]) * (c[0] - p[0]);
            cross * twice_area >= 0.0
        })
    })
}

/// A polygon's extent, and the x range of its topmost and bottommost vertices.
struct Bounds {
    x: [f64; 2],
    y: [f64; 2],
    top_x: [f64; 2],
    bottom_x: [f64; 2],
}

impl Bounds {
    /// `None` for an empty polygon or one with a non-finite coordinate.
    fn of(points: &[[f64; 2]]) -> Option<Bounds> {
        let first = *points.first()?;
        let mut b = Bounds {
            x: [first[0]; 2],
            y: [first[1]; 2],
            top_x: [first[0]; 2],
            bottom_x: [first[0]; 2],
        };
        for &[x, y] in points {
            if !(x.is_finite() && y.is_finite()) {
                return None;
            }
            b.x = [b.x[0].min(x), b.x[1].max(x)];
            let (above, below) = (y < b.y[0], y > b.y[1]);
            b.top_x = extreme_x(b.top_x, &mut b.y[0], x, y, above);
            b.bottom_x = extreme_x(b.bottom_x, &mut b.y[1], x, y, below);
        }
        Some(b)
    }
}

impl Bounds {
    /// The sub-rows within `grow` above and below the polygon, which take the x range of
    /// its top and bottom vertices.
    fn caps(&self, grow: f64) -> [Cap; 2] {
        let n = SAMPLES as f64;
        let cap = |y0: f64, y1: f64, x: [f64; 2]| Cap {
            top: y0 * n,
            bottom: y1 * n,
            x,
        };
        [
            cap(self.y[0] - grow, self.y[0], self.top_x),
            cap(self.y[1], self.y[1] + grow, self.bottom_x),
        ]
    }
}

/// Tracks the x range of the vertices at an extreme y: a new extreme restarts it, a tie
/// extends it.
fn extreme_x(range: [f64; 2], extreme: &mut f64, x: f64, y: f64, beyond: bool) -> [f64; 2] {
    if beyond {
        *extreme = y;
        [x, x]
    } else if y == *extreme {
        [range[0].min(x), range[1].max(x)]
    } else {
        range
    }
}

/// The biased mean colour of a pixel's samples (and a padding byte), for the ~7% edge
/// pixels that the second pass of [`Coverage::resolve`] visits.
fn mean_colour(palette: &Palette, samples: Samples) -> [u8; 4] {
    let sum: u64 = samples
        .to_le_bytes()
        .iter()
        .map(|&idx| palette.packed[usize::from(idx)])
        .sum();
    let half = SAMPLES as u64 / 2;
    let channel = |lane: u32| bias((((sum >> lane) & 0xFFFF) + half) as u16 / SAMPLES as u16);
    [channel(0), channel(16), channel(32), 0]
}

#[cfg(test)]
mod tests {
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
            let [mut fast, mut portable] =
                [vec![1; width * height * 3], vec![2; width * height * 3]];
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
}
