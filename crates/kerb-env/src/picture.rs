//! Pictures of frames: PNG files, nearest-neighbour upscaling, and animated GIFs of episodes.
//!
//! Frames are H×W×3 RGB bytes, row 0 at the top, as the renderer writes them.
//!
//! ```no_run
//! use kerb_env::{GifRecorder, write_png};
//! let frame = vec![0u8; 96 * 96 * 3];
//! write_png("frame.png".as_ref(), 96, 96, &frame).unwrap();
//! let mut gif = GifRecorder::create("episode.gif".as_ref(), 96, 96, 4).unwrap();
//! gif.push(&frame).unwrap();
//! gif.finish().unwrap();
//! ```

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use thiserror::Error;

/// Why a picture could not be written or read.
#[derive(Debug, Error)]
pub enum PictureError {
    /// Creating, writing or opening the file failed.
    #[error("cannot access {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The pixel buffer does not match the stated size.
    #[error("{width}x{height} RGB needs {expected} bytes, got {got}")]
    Size {
        /// Stated width.
        width: usize,
        /// Stated height.
        height: usize,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// The picture would be empty or too large for the format (GIF: 65535 on a side).
    #[error("a {width}x{height} picture cannot be written in this format")]
    Dimensions {
        /// Width after upscaling.
        width: usize,
        /// Height after upscaling.
        height: usize,
    },
    /// The PNG encoder failed.
    #[error("PNG encoding failed")]
    PngEncode(#[from] png::EncodingError),
    /// The PNG decoder failed.
    #[error("PNG decoding failed")]
    PngDecode(#[from] png::DecodingError),
    /// A decoded PNG is not 8-bit RGB.
    #[error("PNG is {0}, only 8-bit RGB is read")]
    PngFormat(String),
    /// The GIF encoder failed.
    #[error("GIF encoding failed")]
    Gif(#[from] gif::EncodingError),
}

/// An RGB picture (H×W×3 bytes, row 0 at the top) whose size has been checked.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl RgbImage {
    /// Wraps `pixels` after checking they hold exactly `width`×`height` RGB pixels.
    pub fn new(width: usize, height: usize, pixels: Vec<u8>) -> Result<RgbImage, PictureError> {
        check_size(width, height, &pixels)?;
        Ok(RgbImage {
            width,
            height,
            pixels,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The RGB bytes.
    pub fn pixels(&self) -> &[u8] {
        &self.pixels
    }

    /// The RGB bytes, owned.
    pub fn into_pixels(self) -> Vec<u8> {
        self.pixels
    }

    /// Each pixel repeated `factor`×`factor` times (0 is taken as 1).
    pub fn upscaled(&self, factor: usize) -> RgbImage {
        let factor = factor.max(1);
        RgbImage {
            width: self.width * factor,
            height: self.height * factor,
            pixels: upscale_nearest(self.width, &self.pixels, factor),
        }
    }
}

fn check_size(width: usize, height: usize, rgb: &[u8]) -> Result<(), PictureError> {
    let expected = width.checked_mul(height).and_then(|n| n.checked_mul(3));
    if expected != Some(rgb.len()) {
        return Err(PictureError::Size {
            width,
            height,
            expected: expected.unwrap_or(usize::MAX),
            got: rgb.len(),
        });
    }
    Ok(())
}

/// Nearest-neighbour upscale of rows `width` pixels wide by an integer `factor` (0 is taken
/// as 1); a trailing partial row is dropped.
pub(crate) fn upscale_nearest(width: usize, rgb: &[u8], factor: usize) -> Vec<u8> {
    let factor = factor.max(1);
    let row_bytes = width * 3;
    if row_bytes == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(rgb.len() * factor * factor);
    for row in rgb.chunks_exact(row_bytes) {
        let start = out.len();
        for px in row.chunks_exact(3) {
            for _ in 0..factor {
                out.extend_from_slice(px);
            }
        }
        for _ in 1..factor {
            out.extend_from_within(start..start + row_bytes * factor);
        }
    }
    out
}

fn create_file(path: &Path) -> Result<BufWriter<File>, PictureError> {
    let file = File::create(path).map_err(|source| PictureError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(BufWriter::new(file))
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> PictureError + '_ {
    move |source| PictureError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes an 8-bit RGB PNG.
pub fn write_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<(), PictureError> {
    check_size(width, height, rgb)?;
    let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
        return Err(PictureError::Dimensions { width, height });
    };
    if w == 0 || h == 0 {
        return Err(PictureError::Dimensions { width, height });
    }
    let mut encoder = png::Encoder::new(create_file(path)?, w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(())
}

/// Reads an 8-bit RGB PNG (as [`write_png`] writes them).
pub fn read_png(path: &Path) -> Result<RgbImage, PictureError> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut reader = png::Decoder::new(BufReader::new(file)).read_info()?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| PictureError::PngFormat("too large to decode".into()))?;
    let mut pixels = vec![0; size];
    let info = reader.next_frame(&mut pixels)?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        let format = format!("{:?} at {:?}", info.color_type, info.bit_depth);
        return Err(PictureError::PngFormat(format));
    }
    pixels.truncate(info.buffer_size());
    RgbImage::new(info.width as usize, info.height as usize, pixels)
}

/// Frame delay of the animation in centiseconds: 2 cs = 50 fps, the env's rate.
pub(crate) const GIF_FRAME_DELAY_CS: u16 = 2;

/// NeuQuant sampling factor for per-frame palettes: 1 is best and slowest, 30 fastest. Our
/// frames are mostly a few flat colours, so a coarse sample still finds every one of them.
pub(crate) const GIF_QUANTISER_SPEED: i32 = 10;

/// Writes an episode as an animated GIF (looping, 50 fps), one frame at a time, so a long
/// episode never sits in memory.
pub struct GifRecorder {
    encoder: gif::Encoder<BufWriter<File>>,
    path: PathBuf,
    width: usize,
    height: usize,
    scale: usize,
    speed: i32,
    frames: usize,
}

impl GifRecorder {
    /// Starts a GIF of `width`×`height` frames, each upscaled `scale` times (0 is taken as 1).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        scale: usize,
    ) -> Result<GifRecorder, PictureError> {
        let scale = scale.max(1);
        let out_w = width.saturating_mul(scale);
        let out_h = height.saturating_mul(scale);
        let (Ok(w), Ok(h)) = (u16::try_from(out_w), u16::try_from(out_h)) else {
            return Err(PictureError::Dimensions {
                width: out_w,
                height: out_h,
            });
        };
        if w == 0 || h == 0 {
            return Err(PictureError::Dimensions {
                width: out_w,
                height: out_h,
            });
        }
        let mut encoder = gif::Encoder::new(create_file(path)?, w, h, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        Ok(GifRecorder {
            encoder,
            path: path.to_path_buf(),
            width,
            height,
            scale,
            speed: GIF_QUANTISER_SPEED,
            frames: 0,
        })
    }

    /// Sets the quantiser speed for the following frames (clamped to 1..=30).
    pub fn set_speed(&mut self, speed: i32) {
        self.speed = speed.clamp(1, 30);
    }

    /// Appends one `width`×`height` RGB frame.
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), PictureError> {
        check_size(self.width, self.height, rgb)?;
        let scaled;
        let pixels = if self.scale == 1 {
            rgb
        } else {
            scaled = upscale_nearest(self.width, rgb, self.scale);
            &scaled
        };
        let (w, h) = (self.width * self.scale, self.height * self.scale);
        // Sizes were checked against u16 in `create`.
        let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, pixels, self.speed);
        frame.delay = GIF_FRAME_DELAY_CS;
        self.encoder.write_frame(&frame)?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Ends the animation and flushes the file.
    pub fn finish(self) -> Result<(), PictureError> {
        let mut writer = self.encoder.into_inner()?;
        writer.flush().map_err(io_error(&self.path))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: usize, height: usize) -> Vec<u8> {
        (0..width * height)
            .flat_map(|i| [(i % 256) as u8, (i / 7 % 256) as u8, 200])
            .collect()
    }

    #[test]
    fn upscale_repeats_each_pixel_in_a_block() {
        let rgb = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12];
        let up = RgbImage::new(2, 2, rgb.to_vec()).unwrap().upscaled(2);
        assert_eq!((up.width(), up.height()), (4, 4));
        let px = |r: usize, c: usize| &up.pixels()[(r * 4 + c) * 3..(r * 4 + c) * 3 + 3];
        assert_eq!(px(0, 0), [1, 2, 3]);
        assert_eq!(px(1, 1), [1, 2, 3]);
        assert_eq!(px(1, 2), [4, 5, 6]);
        assert_eq!(px(3, 0), [7, 8, 9]);
        assert_eq!(px(3, 3), [10, 11, 12]);
        assert_eq!(upscale_nearest(2, &rgb, 0), rgb);
    }

    #[test]
    fn sizes_are_checked() {
        assert!(matches!(
            RgbImage::new(2, 2, vec![0; 11]),
            Err(PictureError::Size {
                expected: 12,
                got: 11,
                ..
            })
        ));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.png");
        assert!(write_png(&path, 0, 0, &[]).is_err());
        assert!(GifRecorder::create(&dir.path().join("x.gif"), 40_000, 2, 2).is_err());
    }

    #[test]
    fn png_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.png");
        let rgb = gradient(37, 11);
        write_png(&path, 37, 11, &rgb).unwrap();
        let back = read_png(&path).unwrap();
        assert_eq!((back.width(), back.height()), (37, 11));
        assert_eq!(back.pixels(), rgb);
    }

    #[test]
    fn gif_holds_every_frame_with_the_50_fps_delay() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.gif");
        let mut gif = GifRecorder::create(&path, 8, 6, 3).unwrap();
        for k in 0..5u8 {
            let frame: Vec<u8> = (0..8 * 6)
                .flat_map(|_| [k * 40, 100, 255 - k * 40])
                .collect();
            gif.push(&frame).unwrap();
        }
        assert!(gif.push(&[0; 5]).is_err());
        assert_eq!(gif.frames(), 5);
        gif.finish().unwrap();

        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::RGBA);
        let mut decoder = options.read_info(File::open(&path).unwrap()).unwrap();
        assert_eq!((decoder.width(), decoder.height()), (24, 18));
        let mut count = 0u8;
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!(frame.delay, GIF_FRAME_DELAY_CS);
            let [r, g, b, _] = frame.buffer[..4] else {
                unreachable!()
            };
            // Flat frames quantise to (nearly) their own colour.
            assert!(
                r.abs_diff(count * 40) <= 2 && g.abs_diff(100) <= 2,
                "{r} {g} {b}"
            );
            count += 1;
        }
        assert_eq!(count, 5);
    }
}
