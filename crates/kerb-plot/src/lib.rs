//! Learning-curve pictures, as the paper's Figure 2 shows training: the return of every
//! episode, its moving average, series of evaluations (each a line through means with ±std
//! bars, in a colour of its own: the in-training validations and a test evaluation, say) and a
//! horizontal reference line such as the human baseline, on labelled axes with numeric ticks.
//!
//! Drawn with `plotters`, as PNG (its bitmap backend, encoded with `png`) or SVG. The machines
//! kerb runs on may have no fonts, so the text face (DejaVu Sans, `assets/fonts/`, with its
//! licence) is compiled in. No HTTP, SQL or files here: the CLI and the service hand in numbers
//! and get bytes back, and `kerb plot` needs nothing of the service.
//!
//! ```no_run
//! use kerb_plot::{EvalPoint, EvalSeries, LearningCurve};
//! let curve = LearningCurve {
//!     title: "seed preset, run 0".into(),
//!     returns: vec![-5.0, 12.0, 40.0],
//!     evaluations: vec![EvalSeries {
//!         label: "evaluation mean ± std".into(),
//!         points: vec![EvalPoint { episode: 2.0, mean: 30.0, std: 4.0 }],
//!     }],
//!     reference: Some((829.0, "human 829".into())),
//!     window: 20,
//! };
//! let png: Vec<u8> = curve.to_png()?;
//! let svg: String = curve.to_svg()?;
//! # Ok::<(), kerb_plot::PlotError>(())
//! ```

pub mod experiment;

use plotters::coord::Shift;
use plotters::prelude::*;
use std::sync::Once;
use thiserror::Error;

/// Image width in pixels.
pub const WIDTH: u32 = 960;
/// Image height in pixels.
pub const HEIGHT: u32 = 540;
/// The paper's human-level score, the reference line of its learning curves (and the
/// dashboard's "human" line).
pub const HUMAN_RETURN: f64 = 829.0;
/// The moving-average window callers use when they have no reason to pick another.
pub const DEFAULT_WINDOW: usize = 20;

/// Ticks aimed for on each axis (the nice step decides the exact count).
const TICKS: f64 = 6.0;
/// The one face every label is set in, registered with plotters under this family name.
const FONT_FAMILY: &str = "sans-serif";
const FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

const GRID: RGBColor = RGBColor(232, 232, 236);
const AXIS: RGBColor = RGBColor(90, 90, 96);
const TEXT: RGBColor = RGBColor(40, 40, 46);
const RAW: RGBColor = RGBColor(170, 196, 232);
const AVERAGE: RGBColor = RGBColor(25, 70, 170);
/// Evaluation series' colours, in order (a fourth series takes the first again).
const EVAL: [RGBColor; 3] = [
    RGBColor(236, 120, 20),
    RGBColor(30, 150, 80),
    RGBColor(130, 60, 170),
];
const REFERENCE: RGBColor = RGBColor(200, 40, 60);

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

/// Evaluations drawn as one series under one legend label.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalSeries {
    /// Legend text.
    pub label: String,
    /// The evaluations, in episode order.
    pub points: Vec<EvalPoint>,
}

impl EvalSeries {
    /// The points that can be drawn: finite episode, mean and std.
    fn drawable(&self) -> impl Iterator<Item = &EvalPoint> {
        self.points
            .iter()
            .filter(|e| e.episode.is_finite() && e.mean.is_finite() && e.std.is_finite())
    }
}

/// What a learning-curve picture shows.
#[derive(Clone, Debug, PartialEq)]
pub struct LearningCurve {
    /// Title line above the plot.
    pub title: String,
    /// Return of episode `i` at index `i`; non-finite values are skipped.
    pub returns: Vec<f64>,
    /// Series of evaluations, each drawn as points with ±std bars joined by a line.
    pub evaluations: Vec<EvalSeries>,
    /// A horizontal line at this return, labelled (e.g. `(829.0, "human 829")`).
    pub reference: Option<(f64, String)>,
    /// Episodes in the moving average (0 is taken as 1).
    pub window: usize,
}

/// The picture could not be made.
#[derive(Debug, Error)]
pub enum PlotError {
    /// plotters could not draw it.
    #[error("could not draw the curve: {0}")]
    Draw(String),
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
        render_png(|area| self.draw(area))
    }

    /// The picture as an SVG document of the same size and look.
    pub fn to_svg(&self) -> Result<String, PlotError> {
        let mut svg = String::new();
        {
            let area = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
            self.draw(&area)?;
            area.present().map_err(drawing)?;
        }
        Ok(svg)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let frame = Frame::fit(self);
        let mut chart = axes(area, &self.title, &frame)?;
        self.draw_series(&mut chart)?;
        legend(&mut chart, self.legend_position(&frame))
    }

    fn draw_series<DB: DrawingBackend>(&self, chart: &mut Chart<'_, DB>) -> Result<(), PlotError> {
        let window = self.window.max(1);
        chart
            .draw_series(LineSeries::new(finite_points(&self.returns), RAW))
            .map_err(drawing)?
            .label("return per episode")
            .legend(|(x, y)| legend_mark(x, y, RAW));
        let average = moving_average(&self.returns, window);
        chart
            .draw_series(LineSeries::new(
                finite_points(&average),
                AVERAGE.stroke_width(3),
            ))
            .map_err(drawing)?
            .label(format!("moving average ({window})"))
            .legend(|(x, y)| legend_mark(x, y, AVERAGE));
        if let Some((value, label)) = &self.reference
            && value.is_finite()
        {
            let x = chart.x_range();
            let line = [(x.start, *value), (x.end, *value)];
            chart
                .draw_series(DashedLineSeries::new(
                    line,
                    12,
                    6,
                    REFERENCE.stroke_width(2),
                ))
                .map_err(drawing)?
                .label(label.clone())
                .legend(|(x, y)| legend_mark(x, y, REFERENCE));
        }
        self.draw_evaluations(chart)
    }

    fn draw_evaluations<DB: DrawingBackend>(
        &self,
        chart: &mut Chart<'_, DB>,
    ) -> Result<(), PlotError> {
        for (series, colour) in self.evaluations.iter().zip(EVAL.iter().cycle()) {
            draw_evaluation_series(chart, series, *colour)?;
        }
        Ok(())
    }

    /// Every evaluation point of every series, (episode, mean).
    fn evaluation_means(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.evaluations
            .iter()
            .flat_map(EvalSeries::drawable)
            .map(|e| (e.episode, e.mean))
    }

    /// The plot corner (top-left first, as in the paper) whose quarter of the plot holds the
    /// fewest points of the curve, so the legend hides the least of it.
    fn legend_position(&self, frame: &Frame) -> SeriesLabelPosition {
        let points = finite_points(&self.returns).chain(self.evaluation_means());
        let (x_mid, y_mid) = (
            (frame.x.min + frame.x.max) / 2.0,
            (frame.y.min + frame.y.max) / 2.0,
        );
        let mut counts = [0usize; 4];
        for (x, y) in points {
            let corner = match (x >= x_mid, y >= y_mid) {
                (false, true) => 0,
                (true, true) => 1,
                (true, false) => 2,
                (false, false) => 3,
            };
            counts[corner] += 1;
        }
        match (0..4).min_by_key(|&c| counts[c]) {
            Some(1) => SeriesLabelPosition::UpperRight,
            Some(2) => SeriesLabelPosition::LowerRight,
            Some(3) => SeriesLabelPosition::LowerLeft,
            _ => SeriesLabelPosition::UpperLeft,
        }
    }
}

/// A white picture with `title`, episode and return axes over `frame` with their ticks, and
/// the grid: what every picture here draws its series on.
fn axes<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    title: &str,
    frame: &Frame,
) -> Result<Chart<'a, DB>, PlotError> {
    register_font();
    area.fill(&WHITE).map_err(drawing)?;
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT_FAMILY, 24).into_font().color(&TEXT))
        .margin_top(12)
        .margin_right(28)
        .margin_left(12)
        .margin_bottom(8)
        .x_label_area_size(52)
        .y_label_area_size(76)
        .build_cartesian_2d(frame.x.min..frame.x.max, frame.y.min..frame.y.max)
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .disable_y_mesh()
        .x_labels(frame.x.ticks().len())
        .y_labels(frame.y.ticks().len())
        .x_label_formatter(&|x| tick_label(*x, frame.x.step))
        .y_label_formatter(&|y| tick_label(*y, frame.y.step))
        .label_style(label_style())
        .axis_desc_style((FONT_FAMILY, 17).into_font().color(&TEXT))
        .x_desc("episode")
        .y_desc("return")
        .axis_style(AXIS)
        .draw()
        .map_err(drawing)?;
    draw_grid(&mut chart, frame)?;
    Ok(chart)
}

/// The labels' face.
fn label_style() -> TextStyle<'static> {
    (FONT_FAMILY, 15).into_font().color(&TEXT)
}

/// The series' legend, boxed, in the corner `position`.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    position: SeriesLabelPosition,
) -> Result<(), PlotError> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font(label_style())
        .background_style(WHITE)
        .border_style(AXIS)
        .margin(12)
        .draw()
        .map_err(drawing)
}

/// The chart type every drawing step works on: episodes × returns.
type Chart<'a, DB> = ChartContext<
    'a,
    DB,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// One series: a line through its means, a ±std bar and a square mark at each point.
fn draw_evaluation_series<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    series: &EvalSeries,
    colour: RGBColor,
) -> Result<(), PlotError> {
    let shown: Vec<&EvalPoint> = series.drawable().collect();
    if shown.is_empty() {
        return Ok(());
    }
    let means = shown.iter().map(|e| (e.episode, e.mean));
    chart
        .draw_series(LineSeries::new(means.clone(), colour.stroke_width(2)))
        .map_err(drawing)?
        .label(series.label.clone())
        .legend(move |(x, y)| legend_mark(x, y, colour));
    let bars = shown.iter().map(|e| {
        ErrorBar::new_vertical(
            e.episode,
            e.mean - e.std,
            e.mean,
            e.mean + e.std,
            colour.filled(),
            9,
        )
    });
    chart.draw_series(bars).map_err(drawing)?;
    let points = means.map(|p| Rectangle::new([(p.0, p.1), (p.0, p.1)], colour.stroke_width(9)));
    chart.draw_series(points).map_err(drawing)?;
    Ok(())
}

/// Grid lines at our own nice ticks (plotters' mesh would pick its own).
fn draw_grid<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    frame: &Frame,
) -> Result<(), PlotError> {
    let vertical = frame
        .x
        .ticks()
        .into_iter()
        .map(|x| vec![(x, frame.y.min), (x, frame.y.max)]);
    let horizontal = frame
        .y
        .ticks()
        .into_iter()
        .map(|y| vec![(frame.x.min, y), (frame.x.max, y)]);
    chart
        .draw_series(
            vertical
                .chain(horizontal)
                .map(|line| PathElement::new(line, GRID)),
        )
        .map_err(drawing)?;
    Ok(())
}

/// The legend's sample of a series: a short thick stroke in its colour.
fn legend_mark(x: i32, y: i32, colour: RGBColor) -> PathElement<(i32, i32)> {
    PathElement::new([(x, y), (x + 24, y)], colour.stroke_width(3))
}

/// `(index, value)` of every finite value.
fn finite_points(values: &[f64]) -> impl Iterator<Item = (f64, f64)> + '_ {
    values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, v)| (i as f64, *v))
}

/// Registers the compiled-in face once per process (plotters keeps a global font table).
fn register_font() {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        // The bytes are a valid TrueType file checked in with the code; a failure here would
        // show as missing text, never as a failed request.
        let _ = plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, FONT);
    });
}

fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

// ----- data to axes -----------------------------------------------------------------------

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

/// The data ranges of both axes.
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
                    .flat_map(EvalSeries::drawable)
                    .flat_map(|e| [e.mean - e.std, e.mean + e.std]),
            )
            .chain(curve.reference.iter().map(|r| r.0))
            .filter(finite);
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        let last_eval = curve
            .evaluation_means()
            .map(|(episode, _)| episode)
            .fold(0.0, f64::max);
        let x_max = (curve.returns.len().saturating_sub(1) as f64)
            .max(last_eval)
            .max(1.0);
        Frame {
            x: Axis::covering(0.0, x_max),
            y: Axis::covering(lo, hi),
        }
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

/// A `WIDTH`×`HEIGHT` picture that `draw` makes on a bitmap, as PNG bytes.
fn render_png(
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError>,
) -> Result<Vec<u8>, PlotError> {
    let mut pixels = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let area = BitMapBackend::with_buffer(&mut pixels, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&area)?;
        area.present().map_err(drawing)?;
    }
    encode_png(&pixels)
}

fn encode_png(pixels: &[u8]) -> Result<Vec<u8>, PlotError> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, WIDTH, HEIGHT);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(pixels)?;
    writer.finish()?;
    Ok(out)
}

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

    /// Pixels of `colour`, or within a few levels of it where a line's edge is smoothed.
    fn count(pixels: &[u8], colour: RGBColor) -> usize {
        let RGBColor(r, g, b) = colour;
        pixels
            .chunks(3)
            .filter(|p| p.iter().zip([r, g, b]).all(|(a, b)| a.abs_diff(b) <= 12))
            .count()
    }

    /// Pixels darker than the grid in the rectangle: text and axis ink.
    fn ink(pixels: &[u8], x0: u32, x1: u32, y0: u32, y1: u32) -> usize {
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| ((y * WIDTH + x) * 3) as usize))
            .filter(|&i| pixels[i..i + 3].iter().all(|&c| c < 160))
            .count()
    }

    fn sample() -> LearningCurve {
        LearningCurve {
            title: "test run".into(),
            returns: (0..300)
                .map(|i| (i as f64 * 0.7).sin() * 80.0 + i as f64 * 2.5)
                .collect(),
            evaluations: vec![
                EvalSeries {
                    label: "validation".into(),
                    points: vec![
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
                },
                EvalSeries {
                    label: "test tracks".into(),
                    points: vec![EvalPoint {
                        episode: 250.0,
                        mean: 620.0,
                        std: 35.0,
                    }],
                },
            ],
            reference: Some((829.0, "human 829".into())),
            window: 20,
        }
    }

    #[test]
    fn draws_every_series_and_the_reference() {
        let (info, pixels) = decode(&sample().to_png().unwrap());
        assert_eq!((info.width, info.height), (WIDTH, HEIGHT));
        assert!(count(&pixels, AVERAGE) > 1000);
        assert!(count(&pixels, RAW) > 1000, "{}", count(&pixels, RAW));
        assert!(count(&pixels, EVAL[0]) > 100, "{}", count(&pixels, EVAL[0]));
        assert!(count(&pixels, EVAL[1]) > 50, "{}", count(&pixels, EVAL[1]));
        // The dashed reference line runs across the plot: two thirds of a ~850-pixel line,
        // 2 pixels thick, less what the legend may hide.
        assert!(
            count(&pixels, REFERENCE) > 600,
            "{}",
            count(&pixels, REFERENCE)
        );
    }

    #[test]
    fn the_legend_avoids_the_data() {
        let mut curve = LearningCurve::new("x", vec![900.0; 50]);
        curve.returns.extend(vec![0.0; 2]);
        // Returns high on the left half: the top-left corner is full, the top right empty.
        curve.returns.extend(vec![f64::NAN; 50]);
        curve.returns.push(0.0);
        let frame = Frame::fit(&curve);
        assert!(matches!(
            curve.legend_position(&frame),
            SeriesLabelPosition::UpperRight
        ));
        assert!(matches!(
            sample().legend_position(&Frame::fit(&sample())),
            SeriesLabelPosition::UpperLeft
        ));
    }

    #[test]
    fn tick_labels_and_titles_are_written_beside_the_axes() {
        let (_, pixels) = decode(&sample().to_png().unwrap());
        assert!(ink(&pixels, 0, 80, 40, HEIGHT - 60) > 200, "y labels");
        assert!(
            ink(&pixels, 100, WIDTH, HEIGHT - 52, HEIGHT) > 200,
            "x labels"
        );
        assert!(ink(&pixels, 100, WIDTH, 0, 40) > 100, "title");
    }

    #[test]
    fn the_svg_has_the_same_series_and_text() {
        let svg = sample().to_svg().unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        for text in [
            "test run",
            "episode",
            "return",
            "human 829",
            "moving average (20)",
            "validation",
            "test tracks",
        ] {
            assert!(svg.contains(text), "{text}");
        }
        assert!(svg.contains("#1946AA"), "the moving average's colour");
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
            assert!(curve.to_svg().is_ok());
        }
        let mut curve = LearningCurve::new("odd text: ~{}é <&>", vec![1.0, 2.0]);
        curve.reference = Some((f64::NAN, "nan".into()));
        curve.evaluations = vec![EvalSeries {
            label: "no drawable point".into(),
            points: vec![EvalPoint {
                episode: f64::NAN,
                mean: 1.0,
                std: f64::INFINITY,
            }],
        }];
        assert!(curve.to_png().is_ok());
        let svg = curve.to_svg().unwrap();
        assert!(svg.contains("&lt;&amp;&gt;"));
        assert!(
            !svg.contains("no drawable point"),
            "a series with nothing to draw has no legend entry"
        );
    }

    #[test]
    fn moving_average_warms_up_and_skips_gaps() {
        assert_eq!(moving_average(&[2.0, 4.0, 6.0], 2), [2.0, 3.0, 5.0]);
        let gaps = moving_average(&[f64::NAN, 4.0], 2);
        assert!(gaps[0].is_nan());
        assert_eq!(gaps[1], 4.0);
    }
}
