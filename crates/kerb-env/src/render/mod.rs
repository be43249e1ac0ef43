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
//!
//! The pieces: `geometry` maps the world onto the surface and lays out the shapes,
//! `score` draws the seven-segment readout, `palette` holds the frame's colours,
//! `coverage` turns polygons into flat and edge pixels and resolves them, and `avx2` has the
//! same coverage and resolve steps written with AVX2 intrinsics (same bits).

#[cfg(target_arch = "x86_64")]
mod avx2;
mod coverage;
mod geometry;
mod palette;
mod score;
#[cfg(test)]
mod tests;

use std::cell::RefCell;

use thiserror::Error;

use super::constants::{
    CAR_SIZE, Colour, FRAME_BYTES, HULL_COLOUR, HULL_POLYGONS_PX, PLAYFIELD, SCALE, STATE_H,
    STATE_W, TREAD_COLOUR, VIDEO_H, VIDEO_W, WHEEL_COLOUR, WHEEL_R, WHEEL_W, WINDOW_H, WINDOW_W,
    ZOOM,
};
use coverage::{Coverage, ceil_within, floor_within, trunc};
use geometry::{
    Affine, BAR_TOP, Camera, MAX_VERTICES, Rect, WorldBox, grass_squares, indicator_bars,
    tread_stripe,
};
use palette::{EDGE, Palette};
use score::{
    GLYPH_ADVANCE, GLYPH_H, GLYPH_W, PixelBox, SCORE_CENTRE, SCORE_TEXT_MAX, ScoreCache,
    format_score, glyph_segments,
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
pub(crate) const MAX_FRAME_SIDE: usize = 16_384;

/// Zoom in surface pixels per world unit at simulated time `t` (§8.2): the camera starts at
/// 0.1·SCALE and reaches ZOOM·SCALE after one second.
pub(crate) fn zoom_at(t: f64) -> f64 {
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
