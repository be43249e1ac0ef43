//! Learning-curve pictures, as the paper's Figure 2 shows training: the return of every
//! episode, its moving average, the periodic evaluations (mean with a ±std bar) and a
//! horizontal reference line such as the human baseline, on labelled axes with numeric ticks.
//!
//! Everything is drawn into an RGB buffer and written as PNG. The machines kerb runs on have
//! no fonts, so text uses a small built-in 5×7 bitmap font (upper case, digits, common
//! punctuation; lower case is drawn upper case). No HTTP, SQL or files here: the CLI and the
//! service hand in numbers and get bytes back.
//!
//! ```no_run
//! use kerb_service::plot::{EvalPoint, LearningCurve};
//! let curve = LearningCurve {
//!     title: "seed preset, run 0".into(),
//!     returns: vec![-5.0, 12.0, 40.0],
//!     evaluations: vec![EvalPoint { episode: 2.0, mean: 30.0, std: 4.0 }],
//!     reference: Some((829.0, "human 829".into())),
//!     window: 20,
//! };
//! let png: Vec<u8> = curve.to_png()?;
//! # Ok::<(), kerb_service::plot::PlotError>(())
//! ```

use thiserror::Error;

/// Image width in pixels.
pub const WIDTH: usize = 960;
/// Image height in pixels.
pub const HEIGHT: usize = 540;
/// The moving-average window callers use when they have no reason to pick another.
pub const DEFAULT_WINDOW: usize = 20;

/// Plot area, in pixels from the top-left corner: room on the left for the tick labels and the
/// vertical axis title, at the top for the title, at the bottom for ticks and the axis title.
const LEFT: i64 = 92;
const RIGHT: i64 = WIDTH as i64 - 28;
const TOP: i64 = 52;
const BOTTOM: i64 = HEIGHT as i64 - 64;
/// Ticks aimed for on each axis (the nice step decides the exact count).
const TICKS: f64 = 6.0;

const BACKGROUND: [u8; 3] = [255, 255, 255];
const GRID: [u8; 3] = [232, 232, 236];
const AXIS: [u8; 3] = [90, 90, 96];
const TEXT: [u8; 3] = [40, 40, 46];
const RAW: [u8; 3] = [170, 196, 232];
const AVERAGE: [u8; 3] = [25, 70, 170];
const EVAL: [u8; 3] = [236, 120, 20];
const REFERENCE: [u8; 3] = [200, 40, 60];

/// An evaluation during training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalPoint {
    /// Training episodes done when it ran (its x position).
    pub episode: f64,
    /// Mean return.
    pub mean: f64,
    /// Standard deviation of the returns.
    pub std: f64,
}

/// What a learning-curve picture shows.
#[derive(Clone, Debug, PartialEq)]
pub struct LearningCurve {
    /// Title line above the plot.
    pub title: String,
    /// Return of episode `i` at index `i`; non-finite values are skipped.
    pub returns: Vec<f64>,
    /// Evaluations, drawn as points with ±std bars joined by a line.
    pub evaluations: Vec<EvalPoint>,
    /// A horizontal line at this return, labelled (e.g. `(829.0, "human 829")`).
    pub reference: Option<(f64, String)>,
    /// Episodes in the moving average (0 is taken as 1).
    pub window: usize,
}

/// The picture could not be made.
#[derive(Debug, Error)]
pub enum PlotError {
    /// The PNG encoder failed.
    #[error("could not encode the curve as PNG: {0}")]
    Encode(#[from] png::EncodingError),
}

impl LearningCurve {
    /// A curve of `returns` with the default window and nothing else on it.
    pub fn new(title: impl Into<String>, returns: Vec<f64>) -> Self {
        LearningCurve {
            title: title.into(),
            returns,
            evaluations: Vec::new(),
            reference: None,
            window: DEFAULT_WINDOW,
        }
    }

    /// The picture as PNG bytes, `WIDTH`×`HEIGHT` RGB.
    pub fn to_png(&self) -> Result<Vec<u8>, PlotError> {
        encode(&self.render().pixels)
    }

    fn render(&self) -> Canvas {
        let frame = Frame::fit(self);
        let mut canvas = Canvas::new();
        grid_and_ticks(&mut canvas, &frame);
        polyline(&mut canvas, &frame, &self.returns, 0, RAW);
        let average = moving_average(&self.returns, self.window.max(1));
        polyline(&mut canvas, &frame, &average, 1, AVERAGE);
        if let Some((value, _)) = &self.reference {
            reference_line(&mut canvas, &frame, *value);
        }
        evaluations(&mut canvas, &frame, &self.evaluations);
        axes(&mut canvas);
        labels(&mut canvas, &self.title);
        legend(&mut canvas, &self.legend_entries());
        canvas
    }

    fn legend_entries(&self) -> Vec<(String, [u8; 3])> {
        let mut entries = vec![("return per episode".to_string(), RAW)];
        entries.push((format!("moving average ({})", self.window.max(1)), AVERAGE));
        if !self.evaluations.is_empty() {
            entries.push(("evaluation mean +/- std".to_string(), EVAL));
        }
        if let Some((_, label)) = &self.reference {
            entries.push((label.clone(), REFERENCE));
        }
        entries
    }
}

// ----- data to pixels ---------------------------------------------------------------------

/// One axis: its data range (tick-aligned) and the tick step.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Axis {
    min: f64,
    max: f64,
    step: f64,
}

impl Axis {
    /// An axis covering `lo..=hi` whose ends fall on ticks of a 1-2-5 step.
    fn covering(lo: f64, hi: f64) -> Axis {
        let (lo, hi) = if hi - lo < 1e-9 {
            (lo - 1.0, hi + 1.0)
        } else {
            (lo, hi)
        };
        let step = nice_step((hi - lo) / TICKS);
        Axis {
            min: (lo / step).floor() * step,
            max: (hi / step).ceil() * step,
            step,
        }
    }

    /// Tick values from `min` to `max`.
    fn ticks(&self) -> Vec<f64> {
        let count = ((self.max - self.min) / self.step).round() as usize;
        (0..=count)
            .map(|i| self.min + i as f64 * self.step)
            .collect()
    }

    /// Where `value` falls between `from` (at `min`) and `to` (at `max`), in pixels.
    fn map(&self, value: f64, from: i64, to: i64) -> i64 {
        let t = (value - self.min) / (self.max - self.min);
        (from as f64 + t * (to - from) as f64).round() as i64
    }
}

/// The smallest 1, 2 or 5 times a power of ten that is at least `raw`.
fn nice_step(raw: f64) -> f64 {
    let magnitude = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * magnitude)
}

/// A tick label with as many decimals as the step needs.
fn tick_label(value: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    let text = format!("{value:.decimals$}");
    // `-0` reads as a glitch.
    if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

/// Maps data coordinates into the plot area.
struct Frame {
    x: Axis,
    y: Axis,
}

impl Frame {
    fn fit(curve: &LearningCurve) -> Frame {
        let finite = |v: &f64| v.is_finite();
        let ys = curve
            .returns
            .iter()
            .copied()
            .chain(
                curve
                    .evaluations
                    .iter()
                    .flat_map(|e| [e.mean - e.std, e.mean + e.std]),
            )
            .chain(curve.reference.iter().map(|r| r.0))
            .filter(finite);
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let last_eval = curve
            .evaluations
            .iter()
            .map(|e| e.episode)
            .filter(finite)
            .fold(0.0, f64::max);
        let x_max = (curve.returns.len().saturating_sub(1) as f64)
            .max(last_eval)
            .max(1.0);
        Frame {
            x: Axis::covering(0.0, x_max),
            y: Axis::covering(lo, hi),
        }
    }

    fn point(&self, x: f64, y: f64) -> (i64, i64) {
        (self.x.map(x, LEFT, RIGHT), self.y.map(y, BOTTOM, TOP))
    }
}

fn moving_average(values: &[f64], window: usize) -> Vec<f64> {
    let mut sum = 0.0;
    let mut count = 0usize;
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            if v.is_finite() {
                sum += v;
                count += 1;
            }
            if i >= window && values[i - window].is_finite() {
                sum -= values[i - window];
                count -= 1;
            }
            if count == 0 {
                f64::NAN
            } else {
                sum / count as f64
            }
        })
        .collect()
}

// ----- drawing ----------------------------------------------------------------------------

fn grid_and_ticks(canvas: &mut Canvas, frame: &Frame) {
    for x in frame.x.ticks() {
        let px = frame.x.map(x, LEFT, RIGHT);
        canvas.fill(px, TOP, px, BOTTOM, GRID);
        canvas.fill(px, BOTTOM, px, BOTTOM + 5, AXIS);
        let label = tick_label(x, frame.x.step);
        canvas.text(px - text_width(&label, 2) / 2, BOTTOM + 10, &label, 2, TEXT);
    }
    for y in frame.y.ticks() {
        let py = frame.y.map(y, BOTTOM, TOP);
        canvas.fill(LEFT, py, RIGHT, py, GRID);
        canvas.fill(LEFT - 5, py, LEFT, py, AXIS);
        let label = tick_label(y, frame.y.step);
        let x = LEFT - 9 - text_width(&label, 2);
        canvas.text(x, py - GLYPH_H as i64, &label, 2, TEXT);
    }
}

fn axes(canvas: &mut Canvas) {
    canvas.fill(LEFT, BOTTOM, RIGHT, BOTTOM + 1, AXIS);
    canvas.fill(LEFT - 1, TOP, LEFT, BOTTOM, AXIS);
}

fn labels(canvas: &mut Canvas, title: &str) {
    let centre = (LEFT + RIGHT) / 2;
    canvas.text(centre - text_width(title, 3) / 2, 14, title, 3, TEXT);
    let x_title = "episode";
    canvas.text(
        centre - text_width(x_title, 2) / 2,
        BOTTOM + 34,
        x_title,
        2,
        TEXT,
    );
    let y_title = "return";
    let middle = (TOP + BOTTOM) / 2;
    canvas.text_up(10, middle + text_width(y_title, 2) / 2, y_title, 2, TEXT);
}

fn polyline(canvas: &mut Canvas, frame: &Frame, values: &[f64], half: i64, colour: [u8; 3]) {
    let points: Vec<(i64, i64)> = values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, v)| frame.point(i as f64, *v))
        .collect();
    match points.as_slice() {
        [only] => canvas.square(only.0, only.1, half + 2, colour),
        _ => {
            for pair in points.windows(2) {
                canvas.line(pair[0], pair[1], half, colour);
            }
        }
    }
}

fn reference_line(canvas: &mut Canvas, frame: &Frame, value: f64) {
    if !value.is_finite() {
        return;
    }
    let y = frame.y.map(value, BOTTOM, TOP);
    let (dash, gap) = (12, 6);
    let mut x = LEFT;
    while x < RIGHT {
        canvas.fill(x, y - 1, (x + dash).min(RIGHT), y, REFERENCE);
        x += dash + gap;
    }
}

fn evaluations(canvas: &mut Canvas, frame: &Frame, evals: &[EvalPoint]) {
    let shown: Vec<&EvalPoint> = evals
        .iter()
        .filter(|e| e.episode.is_finite() && e.mean.is_finite() && e.std.is_finite())
        .collect();
    for pair in shown.windows(2) {
        let from = frame.point(pair[0].episode, pair[0].mean);
        let to = frame.point(pair[1].episode, pair[1].mean);
        canvas.line(from, to, 1, EVAL);
    }
    for e in shown {
        let (x, y) = frame.point(e.episode, e.mean);
        let (_, top) = frame.point(e.episode, e.mean + e.std);
        let (_, bottom) = frame.point(e.episode, e.mean - e.std);
        canvas.fill(x, top, x, bottom, EVAL);
        canvas.fill(x - 4, top, x + 4, top, EVAL);
        canvas.fill(x - 4, bottom, x + 4, bottom, EVAL);
        canvas.square(x, y, 4, EVAL);
    }
}

fn legend(canvas: &mut Canvas, entries: &[(String, [u8; 3])]) {
    let row = 22;
    let width = entries
        .iter()
        .map(|(label, _)| text_width(label, 2))
        .max()
        .unwrap_or(0)
        + 56;
    let height = row * entries.len() as i64 + 8;
    let (x0, y0) = legend_corner(canvas, width, height);
    canvas.fill(x0, y0, x0 + width, y0 + height, BACKGROUND);
    canvas.frame(x0, y0, x0 + width, y0 + height, AXIS);
    for (i, (label, colour)) in entries.iter().enumerate() {
        let y = y0 + 8 + row * i as i64;
        canvas.fill(x0 + 10, y + 5, x0 + 38, y + 8, *colour);
        canvas.text(x0 + 46, y, label, 2, TEXT);
    }
}

/// The top-left corner of the plot-area corner (top-left first, as in the paper) where a
/// `width`×`height` box hides the least of what is drawn.
fn legend_corner(canvas: &Canvas, width: i64, height: i64) -> (i64, i64) {
    let inset = 10;
    let (left, right) = (LEFT + inset, RIGHT - inset - width);
    let (top, bottom) = (TOP + inset, BOTTOM - inset - height);
    [(left, top), (right, top), (right, bottom), (left, bottom)]
        .into_iter()
        .min_by_key(|&(x, y)| canvas.inked(x, y, x + width, y + height))
        .unwrap_or((left, top))
}

fn encode(pixels: &[u8]) -> Result<Vec<u8>, PlotError> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, WIDTH as u32, HEIGHT as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(pixels)?;
    writer.finish()?;
    Ok(out)
}

// ----- the canvas -------------------------------------------------------------------------

struct Canvas {
    pixels: Vec<u8>,
}

impl Canvas {
    fn new() -> Self {
        Canvas {
            pixels: BACKGROUND.repeat(WIDTH * HEIGHT),
        }
    }

    fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if (0..WIDTH as i64).contains(&x) && (0..HEIGHT as i64).contains(&y) {
            let i = (y as usize * WIDTH + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&colour);
        }
    }

    /// Fills the rectangle between two corners, both included.
    fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, colour: [u8; 3]) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.put(x, y, colour);
            }
        }
    }

    /// Pixels in the rectangle that are neither background nor grid.
    fn inked(&self, x0: i64, y0: i64, x1: i64, y1: i64) -> usize {
        (y0.max(0)..=y1.min(HEIGHT as i64 - 1))
            .flat_map(|y| (x0.max(0)..=x1.min(WIDTH as i64 - 1)).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let i = (y as usize * WIDTH + x as usize) * 3;
                let p = &self.pixels[i..i + 3];
                p != BACKGROUND && p != GRID
            })
            .count()
    }

    /// A one-pixel outline.
    fn frame(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, colour: [u8; 3]) {
        self.fill(x0, y0, x1, y0, colour);
        self.fill(x0, y1, x1, y1, colour);
        self.fill(x0, y0, x0, y1, colour);
        self.fill(x1, y0, x1, y1, colour);
    }

    fn square(&mut self, x: i64, y: i64, half: i64, colour: [u8; 3]) {
        self.fill(x - half, y - half, x + half, y + half, colour);
    }

    /// Bresenham, thickened by drawing a small square per point.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), half: i64, colour: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = ((x1 - x0).signum(), (y1 - y0).signum());
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.square(x, y, half, colour);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left corner at (`x`, `y`), each font pixel `scale`² pixels.
    fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, colour: [u8; 3]) {
        self.glyphs(text, scale, colour, |gx, gy| (x + gx, y + gy));
    }

    /// Text read bottom to top, starting at (`x`, `y`) (its bottom-left corner).
    fn text_up(&mut self, x: i64, y: i64, text: &str, scale: i64, colour: [u8; 3]) {
        self.glyphs(text, scale, colour, |gx, gy| (x + gy, y - gx));
    }

    /// Draws `text` left to right in font space, placing each pixel through `place`.
    fn glyphs(
        &mut self,
        text: &str,
        scale: i64,
        colour: [u8; 3],
        place: impl Fn(i64, i64) -> (i64, i64),
    ) {
        for (i, c) in text.chars().enumerate() {
            let origin = i as i64 * ADVANCE as i64 * scale;
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) == 0 {
                        continue;
                    }
                    for (sx, sy) in (0..scale).flat_map(|a| (0..scale).map(move |b| (a, b))) {
                        let gx = origin + col as i64 * scale + sx;
                        let gy = row as i64 * scale + sy;
                        let (px, py) = place(gx, gy);
                        self.put(px, py, colour);
                    }
                }
            }
        }
    }
}

// ----- the font ---------------------------------------------------------------------------

const GLYPH_W: usize = 5;
const GLYPH_H: usize = 7;
/// Glyph width plus one column of spacing.
const ADVANCE: usize = GLYPH_W + 1;

/// Width in pixels of `text` at `scale`, without the trailing spacing column.
fn text_width(text: &str, scale: i64) -> i64 {
    let n = text.chars().count() as i64;
    (n * ADVANCE as i64 - 1).max(0) * scale
}

/// The 5×7 bitmap of `c`: one byte per row, bit 4 the leftmost column. Lower case is drawn
/// as upper case; a character the font lacks is drawn as `?`.
fn glyph(c: char) -> [u8; GLYPH_H] {
    let c = c.to_ascii_uppercase();
    match c {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A'..='Z' => LETTERS[c as usize - 'A' as usize],
        '-' => [0x00, 0x00, 0x00, 0x0E, 0x00, 0x00, 0x00],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x01, 0x02, 0x02, 0x04, 0x08, 0x08, 0x10],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '\'' => [0x04, 0x04, 0x08, 0x00, 0x00, 0x00, 0x00],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '±' => [0x04, 0x04, 0x1F, 0x04, 0x04, 0x00, 0x1F],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04],
    }
}

const LETTERS: [[u8; GLYPH_H]; 26] = [
    [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11], // A
    [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E], // B
    [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E], // C
    [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C], // D
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F], // E
    [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10], // F
    [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F], // G
    [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11], // H
    [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E], // I
    [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C], // J
    [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11], // K
    [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F], // L
    [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11], // M
    [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11], // N
    [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E], // O
    [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10], // P
    [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D], // Q
    [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11], // R
    [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E], // S
    [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04], // T
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E], // U
    [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04], // V
    [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A], // W
    [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11], // X
    [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04], // Y
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F], // Z
];

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (png::OutputInfo, Vec<u8>) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        (info, buf)
    }

    fn count(pixels: &[u8], colour: [u8; 3]) -> usize {
        pixels.chunks(3).filter(|p| *p == colour).count()
    }

    fn pixel(pixels: &[u8], x: i64, y: i64) -> [u8; 3] {
        let i = (y as usize * WIDTH + x as usize) * 3;
        [pixels[i], pixels[i + 1], pixels[i + 2]]
    }

    fn sample() -> LearningCurve {
        LearningCurve {
            title: "test run".into(),
            returns: (0..300)
                .map(|i| (i as f64 * 0.7).sin() * 80.0 + i as f64 * 2.5)
                .collect(),
            evaluations: vec![
                EvalPoint {
                    episode: 100.0,
                    mean: 250.0,
                    std: 30.0,
                },
                EvalPoint {
                    episode: 200.0,
                    mean: 500.0,
                    std: 40.0,
                },
            ],
            reference: Some((829.0, "human 829".into())),
            window: 20,
        }
    }

    #[test]
    fn draws_every_series_and_the_reference() {
        let (info, pixels) = decode(&sample().to_png().unwrap());
        assert_eq!((info.width, info.height), (WIDTH as u32, HEIGHT as u32));
        assert!(count(&pixels, AVERAGE) > 1000);
        assert!(count(&pixels, RAW) > 1000);
        assert!(count(&pixels, EVAL) > 100);
        // The dashed reference line runs across the plot at 829.
        let frame = Frame::fit(&sample());
        let y = frame.y.map(829.0, BOTTOM, TOP);
        let on_line = (LEFT..=RIGHT)
            .filter(|x| pixel(&pixels, *x, y) == REFERENCE)
            .count();
        // Dashes cover two thirds; the legend may hide part of the rest.
        assert!(on_line as i64 > (RIGHT - LEFT) / 3, "{on_line}");
    }

    #[test]
    fn the_legend_avoids_the_data() {
        let mut canvas = Canvas::new();
        canvas.fill(LEFT, TOP, (LEFT + RIGHT) / 2, (TOP + BOTTOM) / 2, AVERAGE);
        let (x, y) = legend_corner(&canvas, 100, 50);
        assert!(
            x > (LEFT + RIGHT) / 2 && y < (TOP + BOTTOM) / 2,
            "top right"
        );
    }

    #[test]
    fn tick_labels_are_written_beside_the_axes() {
        let (_, pixels) = decode(&sample().to_png().unwrap());
        let text_in = |x0: i64, x1: i64, y0: i64, y1: i64| {
            (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|(x, y)| pixel(&pixels, *x, *y) == TEXT)
                .count()
        };
        assert!(text_in(0, LEFT - 6, TOP, BOTTOM) > 200, "y labels");
        assert!(
            text_in(LEFT, RIGHT, BOTTOM + 8, HEIGHT as i64) > 200,
            "x labels"
        );
        assert!(text_in(LEFT, RIGHT, 0, TOP - 8) > 100, "title");
    }

    #[test]
    fn axes_end_on_nice_ticks() {
        let axis = Axis::covering(-5.0, 867.9);
        assert_eq!((axis.min, axis.max, axis.step), (-200.0, 1000.0, 200.0));
        assert_eq!(axis.ticks().len(), 7);
        assert_eq!(nice_step(0.13), 0.2);
        assert_eq!(nice_step(230.0), 500.0);
        assert_eq!(Axis::covering(3.0, 3.0).ticks().first(), Some(&2.0));
    }

    #[test]
    fn tick_labels_use_the_decimals_the_step_needs() {
        assert_eq!(tick_label(1500.0, 250.0), "1500");
        assert_eq!(tick_label(0.5, 0.5), "0.5");
        assert_eq!(tick_label(-0.0, 0.2), "0.0");
        assert_eq!(tick_label(-200.0, 200.0), "-200");
    }

    #[test]
    fn empty_and_degenerate_inputs_still_render() {
        for returns in [vec![], vec![5.0], vec![f64::NAN, 1.0], vec![f64::INFINITY]] {
            let mut curve = LearningCurve::new("x", returns);
            curve.window = 0;
            assert!(curve.to_png().is_ok());
        }
        let mut curve = LearningCurve::new("odd text: ~{}é", vec![1.0, 2.0]);
        curve.reference = Some((f64::NAN, "nan".into()));
        assert!(curve.to_png().is_ok());
    }

    #[test]
    fn moving_average_warms_up_and_skips_gaps() {
        assert_eq!(moving_average(&[2.0, 4.0, 6.0], 2), [2.0, 3.0, 5.0]);
        let gaps = moving_average(&[f64::NAN, 4.0], 2);
        assert!(gaps[0].is_nan());
        assert_eq!(gaps[1], 4.0);
    }

    #[test]
    fn the_font_has_distinct_digits() {
        let digits: Vec<[u8; GLYPH_H]> = ('0'..='9').map(glyph).collect();
        for (i, a) in digits.iter().enumerate() {
            assert!(digits[i + 1..].iter().all(|b| b != a), "digit {i}");
        }
        assert_eq!(glyph('a'), glyph('A'));
        assert_eq!(text_width("ab", 2), 22);
    }
}
