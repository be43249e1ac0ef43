//! The learning-curve image: return per episode, its moving average and the evaluation
//! points (mean with a ±std bar), drawn into an RGB buffer and written as PNG. No text: the
//! machine has no fonts, and the numbers are one request away in `/episodes`.

use thiserror::Error;

/// Image size.
const WIDTH: usize = 800;
const HEIGHT: usize = 400;
const MARGIN: usize = 24;
/// Episodes in the moving average.
const WINDOW: usize = 20;

const BACKGROUND: [u8; 3] = [255, 255, 255];
const AXIS: [u8; 3] = [120, 120, 120];
const ZERO: [u8; 3] = [215, 215, 215];
const RAW: [u8; 3] = [160, 190, 230];
const AVERAGE: [u8; 3] = [20, 60, 160];
const EVAL: [u8; 3] = [210, 40, 40];

/// An evaluation during training.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalPoint {
    /// Training episodes done when it ran.
    pub episode: f64,
    /// Mean return.
    pub mean: f64,
    /// Standard deviation of the returns.
    pub std: f64,
}

/// The PNG encoder failed.
#[derive(Debug, Error)]
#[error("could not encode the curve: {0}")]
pub struct PlotError(#[from] png::EncodingError);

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

    fn square(&mut self, x: i64, y: i64, half: i64, colour: [u8; 3]) {
        for dy in -half..=half {
            for dx in -half..=half {
                self.put(x + dx, y + dy, colour);
            }
        }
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
}

/// Maps data coordinates into the plot area.
struct Frame {
    x_max: f64,
    y_min: f64,
    y_max: f64,
}

impl Frame {
    fn fit(returns: &[f64], evals: &[EvalPoint]) -> Frame {
        let values = returns
            .iter()
            .copied()
            .chain(evals.iter().flat_map(|e| [e.mean - e.std, e.mean + e.std]))
            .filter(|v| v.is_finite());
        let (lo, hi) = values.fold((0.0f64, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let pad = ((hi - lo) * 0.05).max(1.0);
        let last_eval = evals.iter().map(|e| e.episode).fold(0.0, f64::max);
        Frame {
            x_max: (returns.len().saturating_sub(1) as f64)
                .max(last_eval)
                .max(1.0),
            y_min: lo - pad,
            y_max: hi + pad,
        }
    }

    fn point(&self, x: f64, y: f64) -> (i64, i64) {
        let w = (WIDTH - 2 * MARGIN) as f64;
        let h = (HEIGHT - 2 * MARGIN) as f64;
        let px = MARGIN as f64 + x / self.x_max * w;
        let py = MARGIN as f64 + (self.y_max - y) / (self.y_max - self.y_min) * h;
        (px.round() as i64, py.round() as i64)
    }
}

fn moving_average(values: &[f64]) -> Vec<f64> {
    let mut sum = 0.0;
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            sum += v;
            if i >= WINDOW {
                sum -= values[i - WINDOW];
            }
            sum / (i + 1).min(WINDOW) as f64
        })
        .collect()
}

fn polyline(canvas: &mut Canvas, frame: &Frame, values: &[f64], half: i64, colour: [u8; 3]) {
    let points: Vec<(i64, i64)> = values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, v)| frame.point(i as f64, *v))
        .collect();
    match points.as_slice() {
        [only] => canvas.square(only.0, only.1, half + 1, colour),
        _ => {
            for pair in points.windows(2) {
                canvas.line(pair[0], pair[1], half, colour);
            }
        }
    }
}

fn axes(canvas: &mut Canvas, frame: &Frame) {
    let origin = frame.point(0.0, frame.y_min);
    let right = frame.point(frame.x_max, frame.y_min);
    let top = frame.point(0.0, frame.y_max);
    if frame.y_min < 0.0 && frame.y_max > 0.0 {
        canvas.line(
            frame.point(0.0, 0.0),
            frame.point(frame.x_max, 0.0),
            0,
            ZERO,
        );
    }
    canvas.line(origin, right, 0, AXIS);
    canvas.line(origin, top, 0, AXIS);
}

/// The curve as PNG bytes.
pub fn learning_curve(returns: &[f64], evals: &[EvalPoint]) -> Result<Vec<u8>, PlotError> {
    let frame = Frame::fit(returns, evals);
    let mut canvas = Canvas::new();
    axes(&mut canvas, &frame);
    polyline(&mut canvas, &frame, returns, 0, RAW);
    polyline(&mut canvas, &frame, &moving_average(returns), 1, AVERAGE);
    for e in evals
        .iter()
        .filter(|e| e.mean.is_finite() && e.std.is_finite())
    {
        let (x, y) = frame.point(e.episode, e.mean);
        canvas.line(
            frame.point(e.episode, e.mean - e.std),
            frame.point(e.episode, e.mean + e.std),
            0,
            EVAL,
        );
        canvas.square(x, y, 3, EVAL);
    }
    encode(&canvas.pixels)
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

    #[test]
    fn draws_returns_average_and_evaluations() {
        let returns: Vec<f64> = (0..50)
            .map(|i| (i as f64).sin() * 10.0 + i as f64)
            .collect();
        let evals = [EvalPoint {
            episode: 25.0,
            mean: 20.0,
            std: 3.0,
        }];
        let (info, pixels) = decode(&learning_curve(&returns, &evals).unwrap());
        assert_eq!((info.width, info.height), (WIDTH as u32, HEIGHT as u32));
        assert!(count(&pixels, AVERAGE) > 500);
        assert!(count(&pixels, RAW) > 100);
        assert!(count(&pixels, EVAL) >= 49);
    }

    #[test]
    fn empty_and_degenerate_inputs_still_render() {
        for returns in [vec![], vec![5.0], vec![f64::NAN, 1.0]] {
            assert!(learning_curve(&returns, &[]).is_ok());
        }
    }

    #[test]
    fn moving_average_warms_up() {
        assert_eq!(moving_average(&[2.0, 4.0]), [2.0, 3.0]);
    }
}
