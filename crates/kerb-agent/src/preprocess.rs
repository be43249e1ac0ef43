//! Frame preprocessing: each [`PreprocessMode`] is defined once here, plus frame stacking and the
//! seed code's road-visibility test.
//!
//! Every mode produces values that are exactly `k/255` (gray modes) or `0/1` (road mask), so
//! states are stored as `u8` planes and turned into floats only when the network reads them,
//! through [`PreprocessMode::input_scale`].

use super::config::{AgentConfig, PreprocessMode};
use kerb_env::{FRAME_BYTES, STATE_H, STATE_W};
use thiserror::Error;

/// Rows the paper's crop keeps: `int(96 · 0.85)`.
pub const PAPER_CROP_ROWS: usize = 81;
/// Rows `gray` keeps when cropping: the playfield above the 12-row indicator bar.
pub const GRAY_CROP_ROWS: usize = 84;
/// Inclusive channel range the seed code's `cv2.inRange` treats as road.
const ROAD_RANGE: std::ops::RangeInclusive<u8> = 100..=150;

/// Why a frame was refused.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum PreprocessError {
    /// The frame is not a 96×96 RGB image.
    #[error("frame has {got} bytes, expected {expected} (96×96 RGB)")]
    FrameSize {
        /// Bytes given.
        got: usize,
        /// Bytes of one observation.
        expected: usize,
    },
}

impl PreprocessMode {
    /// Stable name, as in configs.
    pub fn name(self) -> &'static str {
        self.into()
    }

    /// Height and width of one preprocessed plane.
    pub fn plane_shape(self, gray_crop: bool) -> (usize, usize) {
        match self {
            PreprocessMode::Seed => (STATE_H, STATE_W),
            PreprocessMode::Paper => (PAPER_CROP_ROWS, STATE_W),
            PreprocessMode::Gray if gray_crop => (GRAY_CROP_ROWS, STATE_W),
            PreprocessMode::Gray => (STATE_H, STATE_W),
        }
    }

    /// Factor turning a stored `u8` value into the network's input value.
    pub fn input_scale(self) -> f32 {
        match self {
            PreprocessMode::Seed | PreprocessMode::Gray => 1.0 / 255.0,
            PreprocessMode::Paper => 1.0,
        }
    }

    /// Writes the plane of `frame` (96×96 RGB, already size-checked) into `out`.
    fn write_plane(self, frame: &[u8], rows: usize, out: &mut [u8]) {
        let pixels = frame[..rows * STATE_W * 3].chunks_exact(3);
        for (dst, px) in out.iter_mut().zip(pixels) {
            *dst = match self {
                PreprocessMode::Seed => bgr2gray_on_rgb(px[0], px[1], px[2]),
                PreprocessMode::Gray => luminance(px[0], px[1], px[2]),
                PreprocessMode::Paper => u8::from(is_road(px)),
            };
        }
    }
}

/// OpenCV's fixed-point `COLOR_BGR2GRAY` fed an RGB pixel, as the seed code did: the R and B
/// weights are swapped relative to standard luminance.
pub fn bgr2gray_on_rgb(r: u8, g: u8, b: u8) -> u8 {
    fixed_point_gray(b, g, r)
}

/// Standard luminance 0.299·R + 0.587·G + 0.114·B in OpenCV's fixed point (`COLOR_RGB2GRAY`).
pub fn luminance(r: u8, g: u8, b: u8) -> u8 {
    fixed_point_gray(r, g, b)
}

/// OpenCV's 14-bit weights (4899, 9617, 1868) sum to 2^14, so the result never exceeds 255.
fn fixed_point_gray(r: u8, g: u8, b: u8) -> u8 {
    let v = (4899 * r as u32 + 9617 * g as u32 + 1868 * b as u32 + 8192) >> 14;
    v as u8
}

fn is_road(px: &[u8]) -> bool {
    px.iter().all(|c| ROAD_RANGE.contains(c))
}

/// The seed code's road-visibility test: any pixel of the top 81 rows with all three channels
/// in [100, 150]. A short buffer is tested as far as it goes.
pub fn road_visible(frame: &[u8]) -> bool {
    let end = frame.len().min(PAPER_CROP_ROWS * STATE_W * 3);
    frame[..end].chunks_exact(3).any(is_road)
}

/// Turns frames into stacked `u8` states (channels oldest first, newest last).
#[derive(Clone, Debug)]
pub struct Preprocessor {
    mode: PreprocessMode,
    channels: usize,
    height: usize,
    width: usize,
    stack: Vec<u8>,
}

impl Preprocessor {
    /// A preprocessor for the config's mode, crop and stack depth (a depth of 0 counts as 1).
    pub fn new(config: &AgentConfig) -> Self {
        let (height, width) = config.preprocess.plane_shape(config.gray_crop);
        let channels = config.frame_stack.max(1);
        Preprocessor {
            mode: config.preprocess,
            channels,
            height,
            width,
            stack: vec![0; channels * height * width],
        }
    }

    /// (channels, height, width) of the states it returns.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.channels, self.height, self.width)
    }

    /// Bytes of one state.
    pub fn state_len(&self) -> usize {
        self.stack.len()
    }

    /// The mode it applies.
    pub fn mode(&self) -> PreprocessMode {
        self.mode
    }

    /// The first frame of an episode: every stacked channel becomes this frame.
    pub fn reset(&mut self, frame: &[u8]) -> Result<&[u8], PreprocessError> {
        check_frame(frame)?;
        let plane = self.height * self.width;
        let (first, rest) = self.stack.split_at_mut(plane);
        self.mode.write_plane(frame, self.height, first);
        for chunk in rest.chunks_exact_mut(plane) {
            chunk.copy_from_slice(first);
        }
        Ok(&self.stack)
    }

    /// A later frame: the oldest channel drops out and this frame becomes the newest.
    pub fn push(&mut self, frame: &[u8]) -> Result<&[u8], PreprocessError> {
        check_frame(frame)?;
        let plane = self.height * self.width;
        self.stack.copy_within(plane.., 0);
        let start = self.stack.len() - plane;
        self.mode
            .write_plane(frame, self.height, &mut self.stack[start..]);
        Ok(&self.stack)
    }
}

fn check_frame(frame: &[u8]) -> Result<(), PreprocessError> {
    if frame.len() == FRAME_BYTES {
        Ok(())
    } else {
        Err(PreprocessError::FrameSize {
            got: frame.len(),
            expected: FRAME_BYTES,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::Preset;

    /// A frame of grass with one road pixel at (row, col) and a car-red pixel next to it.
    fn crafted_frame(road_row: usize) -> Vec<u8> {
        let mut f = [102u8, 204, 102].repeat(STATE_H * STATE_W);
        let at = |row: usize, col: usize| (row * STATE_W + col) * 3;
        f[at(road_row, 5)..at(road_row, 5) + 3].copy_from_slice(&[102, 104, 150]);
        f[at(road_row, 6)..at(road_row, 6) + 3].copy_from_slice(&[204, 0, 0]);
        f
    }

    fn config(mode: PreprocessMode, crop: bool, stack: usize) -> AgentConfig {
        let mut c = Preset::Seed.hyperparameters().agent;
        c.preprocess = mode;
        c.gray_crop = crop;
        c.frame_stack = stack;
        c
    }

    #[test]
    fn seed_mode_swaps_red_and_blue_weights() {
        // Grass (102,204,102): (1868·102 + 9617·204 + 4899·102 + 8192) >> 14 = 162.
        assert_eq!(bgr2gray_on_rgb(102, 204, 102), 162);
        // Car red (204,0,0): 1868·204 = 381072, +8192 = 389264, >> 14 = 23.
        assert_eq!(bgr2gray_on_rgb(204, 0, 0), 23);
        assert_eq!(luminance(204, 0, 0), 61);
        assert_eq!(bgr2gray_on_rgb(255, 255, 255), 255);
        let mut p = Preprocessor::new(&config(PreprocessMode::Seed, false, 1));
        assert_eq!(p.shape(), (1, 96, 96));
        let frame = crafted_frame(10);
        let s = p.reset(&frame).unwrap();
        assert_eq!(s[0], 162);
        assert_eq!(s[10 * 96 + 6], 23);
        assert_eq!(PreprocessMode::Seed.input_scale(), 1.0 / 255.0);
    }

    #[test]
    fn paper_mode_masks_the_road_in_the_top_81_rows() {
        let mut p = Preprocessor::new(&config(PreprocessMode::Paper, false, 1));
        assert_eq!(p.shape(), (1, 81, 96));
        let s = p.reset(&crafted_frame(80)).unwrap().to_vec();
        assert_eq!(s.iter().map(|&v| v as usize).sum::<usize>(), 1);
        assert_eq!(s[80 * 96 + 5], 1);
        // Row 81 is cropped away.
        let s = p.reset(&crafted_frame(81)).unwrap();
        assert!(s.iter().all(|&v| v == 0));
    }

    #[test]
    fn gray_mode_crops_to_84_rows_and_stacks_oldest_first() {
        let mut p = Preprocessor::new(&config(PreprocessMode::Gray, true, 3));
        assert_eq!(p.shape(), (3, 84, 96));
        let plane = 84 * 96;
        let grass = luminance(102, 204, 102);
        assert_eq!(grass, 162);
        let s = p.reset(&crafted_frame(3)).unwrap().to_vec();
        assert!((0..3).all(|c| s[c * plane + 3 * 96 + 6] == 61));
        let s = p.push(&crafted_frame(4)).unwrap().to_vec();
        assert_eq!(s[3 * 96 + 6], 61);
        assert_eq!(s[2 * plane + 3 * 96 + 6], grass);
        assert_eq!(s[2 * plane + 4 * 96 + 6], 61);
        assert_eq!(s[plane + 4 * 96 + 6], grass);
    }

    #[test]
    fn road_visibility_uses_the_81_row_crop() {
        assert!(road_visible(&crafted_frame(80)));
        assert!(!road_visible(&crafted_frame(81)));
        assert!(!road_visible(&[]));
    }

    #[test]
    fn wrong_frame_size_is_an_error() {
        let mut p = Preprocessor::new(&config(PreprocessMode::Seed, false, 1));
        assert_eq!(
            p.push(&[0; 10]).unwrap_err(),
            PreprocessError::FrameSize {
                got: 10,
                expected: FRAME_BYTES
            }
        );
    }
}
