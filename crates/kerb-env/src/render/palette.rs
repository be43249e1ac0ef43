//! Colours: the frame's palette, each colour truncated to integers as the reference draws them,
//! with its smoothscale-biased value for pixels one colour covers.

use crate::constants::Colour;

/// Marks a pixel whose colour lives in its samples; palette indices stay below it.
pub(super) const EDGE: u8 = u8::MAX;

/// The frame's colours, each truncated to integers as the reference draws them. Fixed-size
/// tables indexed by a `u8` need no bounds checks in the resolve loop.
#[derive(Clone, Debug)]
pub(super) struct Palette {
    pub(super) len: usize,
    /// Colour as drawn on the surface, one channel per 16-bit lane (r | g << 16 | b << 32),
    /// so the samples of a pixel sum with one add each.
    pub(super) packed: [u64; 256],
    /// Colour after the smoothscale bias, for pixels covered by one colour; the fourth byte
    /// is padding so that a pixel is written with one 4-byte store.
    pub(super) biased: [[u8; 4]; 256],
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
    pub(super) fn clear(&mut self) {
        self.len = 0;
    }

    /// The index of `colour`, added if new. A frame has a handful of colours; should a scene
    /// bring more than 255, the extra ones share the last slot rather than fail.
    pub(super) fn intern(&mut self, colour: Colour) -> u8 {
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
pub(super) fn bias(v: u16) -> u8 {
    v.saturating_sub(2).min(255) as u8
}
