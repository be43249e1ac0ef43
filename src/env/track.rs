//! Procedural tracks exactly as Gymnasium's CarRacing-v3 builds them (spec §3): checkpoints,
//! the centre-line "turtle" traversal, one-lap extraction, the closing check, curbs and tiles.

use super::constants::Colour;
use super::rng::Pcg64;

/// One centre-line point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackPoint {
    /// Polar angle as the reference records it (may be negative past the last checkpoint).
    pub alpha: f64,
    /// Mid-step heading (0 = towards +y); can jump by 2π between neighbours, as the reference.
    pub beta: f64,
    /// World x.
    pub x: f64,
    /// World y.
    pub y: f64,
}

/// A road tile: the quad between centre-line points i−1 and i, and its optional curb.
#[derive(Clone, Debug, PartialEq)]
pub struct Tile {
    /// Vertex order A_l, A_r, B_r, B_l as the reference (A = point i, B = point i−1).
    pub quad: [[f64; 2]; 4],
    /// The curb polygon on the inside of a sustained turn, if this tile has one.
    pub curb: Option<[[f64; 2]; 4]>,
    /// Curb colour (white on even tiles, red on odd), meaningful when `curb` is set.
    pub curb_colour: Colour,
}

/// A generated track.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    /// The closed centre line, index 0 just past the start line.
    pub points: Vec<TrackPoint>,
    /// One tile per centre-line point, same indices.
    pub tiles: Vec<Tile>,
    /// How many generation attempts the RNG needed (1 on ~94% of seeds).
    pub attempts: u32,
}

impl Track {
    /// Builds the track from the generator's next draws, retrying failed attempts with fresh
    /// draws exactly as the reference does.
    pub fn generate(rng: &mut Pcg64) -> Track {
        let _ = rng;
        todo!("track generation")
    }

    /// Number of tiles (N): each is worth 1000/N.
    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    /// Number of tiles with a curb.
    pub fn curb_count(&self) -> usize {
        self.tiles.iter().filter(|t| t.curb.is_some()).count()
    }

    /// Perimeter of the closed centre-line polyline, closing segment included.
    pub fn length(&self) -> f64 {
        let n = self.points.len();
        (0..n)
            .map(|i| {
                let a = self.points[i];
                let b = self.points[(i + 1) % n];
                (a.x - b.x).hypot(a.y - b.y)
            })
            .sum()
    }
}
