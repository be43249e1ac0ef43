//! The score readout: our own bold seven-segment digits, drawn as rectangles, with the last
//! frame's score cached so an unchanged readout is not laid out again.

use super::geometry::Rect;

/// Centre of the score box on the flipped surface.
pub(super) const SCORE_CENTRE: [f64; 2] = [60.0, 750.0];
/// Glyph cell in surface pixels: ~30 px cap height and a 24 px advance, like FreeSans Bold 42.
pub(super) const GLYPH_W: f64 = 20.0;
pub(super) const GLYPH_H: f64 = 30.0;
pub(super) const GLYPH_ADVANCE: f64 = 24.0;
pub(super) const STROKE: f64 = 6.0;
/// Longest score text we draw; larger magnitudes are clamped to it.
pub(super) const SCORE_TEXT_MAX: usize = 8;

/// Segments a–g of a seven-segment cell, as rectangles relative to the glyph's top-left.
pub(super) const SEGMENTS: [Rect; 7] = {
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
pub(super) fn glyph_bits(ch: u8) -> u8 {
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

pub(super) fn glyph_segments(ch: u8) -> impl Iterator<Item = Rect> {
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
pub(super) fn format_score(score: f64, buf: &mut [u8; SCORE_TEXT_MAX]) -> usize {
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
pub(super) struct PixelBox {
    pub(super) rows: std::ops::Range<usize>,
    pub(super) cols: std::ops::Range<usize>,
}

impl PixelBox {
    pub(super) fn meets(&self, other: &PixelBox) -> bool {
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
pub(super) struct ScoreCache {
    pub(super) text: [u8; SCORE_TEXT_MAX],
    pub(super) len: usize,
    pub(super) area: PixelBox,
    pub(super) rgb: Vec<u8>,
}

impl ScoreCache {
    /// Whether the cache holds the readout of `text` over `area`.
    pub(super) fn holds(&self, text: &[u8], area: &PixelBox) -> bool {
        self.len > 0 && self.text[..self.len] == *text && self.area == *area
    }

    /// Copies the cached pixels into the frame.
    pub(super) fn paste(&self, out: &mut [u8], width: usize) {
        let mut from = 0;
        for bytes in self.area.row_bytes(width) {
            let n = bytes.len();
            out[bytes].copy_from_slice(&self.rgb[from..from + n]);
            from += n;
        }
    }

    /// Remembers the frame's pixels of `area` as the readout of `text`.
    pub(super) fn keep(&mut self, text: &[u8], area: PixelBox, out: &[u8], width: usize) {
        self.rgb.clear();
        for bytes in area.row_bytes(width) {
            self.rgb.extend_from_slice(&out[bytes]);
        }
        self.text[..text.len()].copy_from_slice(text);
        self.len = text.len();
        self.area = area;
    }
}
