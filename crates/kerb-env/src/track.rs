//! Procedural tracks exactly as Gymnasium's CarRacing-v3 builds them (spec §3): checkpoints,
//! the centre-line "turtle" traversal, one-lap extraction, the closing check, curbs and tiles.
//!
//! Everything is f64 in the reference's operation order, so a seed gives the very same track as
//! Gymnasium (checked against golden data to 1e-9 in `tests/env_track.rs`).

use super::constants::{
    BORDER, BORDER_MIN_COUNT, CHECKPOINTS, CURB_RED, CURB_WHITE, Colour, SCALE, START_ALPHA,
    TRACK_DETAIL_STEP, TRACK_RAD, TRACK_TURN_RATE, TRACK_WIDTH,
};
use super::rng::Pcg64;
use std::f64::consts::PI;

/// Step budget of one traversal (the reference's `no_freeze`).
const TRAVERSAL_BUDGET: u32 = 2500;
/// Laps the turtle drives before it stops (it stops once `laps > 4`).
const TRAVERSAL_LAPS: u32 = 4;
/// Lateral dead band of the turtle's steering, in scaled units.
const TURN_DEAD_BAND: f64 = 0.3;
/// Turn per scaled unit of lateral offset.
const TURN_GAIN: f64 = 0.001;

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
    /// What the tile adds to the road colour before any car part touches it: (i mod 3)·2.55.
    pub stripe: f64,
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

/// A checkpoint the turtle steers towards: polar angle and position.
#[derive(Clone, Copy, Debug)]
struct Checkpoint {
    alpha: f64,
    x: f64,
    y: f64,
}

impl Track {
    /// Builds the track from the generator's next draws, retrying failed attempts with fresh
    /// draws exactly as the reference does.
    pub fn generate(rng: &mut Pcg64) -> Track {
        let mut attempts = 0;
        loop {
            attempts += 1;
            let checkpoints = draw_checkpoints(rng);
            if let Some(points) = lap_from_traversal(&traverse(&checkpoints)) {
                return Track::from_points(points, attempts);
            }
        }
    }

    /// Builds tiles and curbs for a closed centre line (used by `generate`, and by tests that
    /// need a hand-made track).
    pub fn from_points(points: Vec<TrackPoint>, attempts: u32) -> Track {
        let flags = curb_flags(&points);
        let tiles = (0..points.len())
            .map(|i| build_tile(&points, i, flags[i]))
            .collect();
        Track {
            points,
            tiles,
            attempts,
        }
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

/// §3.1: 24 draws per attempt (noise then radius for every checkpoint, even the two whose
/// values are then overridden).
fn draw_checkpoints(rng: &mut Pcg64) -> [Checkpoint; CHECKPOINTS] {
    let count = CHECKPOINTS as f64;
    std::array::from_fn(|c| {
        let noise = rng.uniform(0.0, 2.0 * PI * 1.0 / count);
        let mut alpha = 2.0 * PI * c as f64 / count + noise;
        let mut rad = rng.uniform(TRACK_RAD / 3.0, TRACK_RAD);
        if c == 0 {
            alpha = 0.0;
            rad = 1.5 * TRACK_RAD;
        }
        if c == CHECKPOINTS - 1 {
            alpha = 2.0 * PI * c as f64 / count;
            rad = 1.5 * TRACK_RAD;
        }
        Checkpoint {
            alpha,
            x: rad * alpha.cos(),
            y: rad * alpha.sin(),
        }
    })
}

/// §3.2 step 4: the checkpoint the turtle heads for, advancing `dest_i` (never reset). Points
/// past the last checkpoint get their alpha shifted by −2π, as the reference records them.
fn find_destination(
    checkpoints: &[Checkpoint; CHECKPOINTS],
    dest_i: &mut usize,
    alpha: &mut f64,
) -> Checkpoint {
    loop {
        loop {
            let dest = checkpoints[*dest_i % CHECKPOINTS];
            if *alpha <= dest.alpha {
                return dest;
            }
            *dest_i += 1;
            if dest_i.is_multiple_of(CHECKPOINTS) {
                break;
            }
        }
        *alpha -= 2.0 * PI;
    }
}

/// §3.2: drives the turtle five laps around the checkpoints and records every step.
fn traverse(checkpoints: &[Checkpoint; CHECKPOINTS]) -> Vec<TrackPoint> {
    let (mut x, mut y, mut beta) = (1.5 * TRACK_RAD, 0.0_f64, 0.0_f64);
    let mut dest_i = 0;
    let mut laps = 0;
    let mut visited_other_side = false;
    let mut budget = TRAVERSAL_BUDGET;
    let mut points = Vec::with_capacity(1800);
    loop {
        let mut alpha = y.atan2(x);
        if visited_other_side && alpha > 0.0 {
            laps += 1;
            visited_other_side = false;
        }
        if alpha < 0.0 {
            visited_other_side = true;
            alpha += 2.0 * PI;
        }
        let dest = find_destination(checkpoints, &mut dest_i, &mut alpha);
        let (r1x, r1y) = (beta.cos(), beta.sin());
        let (p1x, p1y) = (-r1y, r1x);
        let mut proj = r1x * (dest.x - x) + r1y * (dest.y - y);
        while beta - alpha > 1.5 * PI {
            beta -= 2.0 * PI;
        }
        while beta - alpha < -1.5 * PI {
            beta += 2.0 * PI;
        }
        let prev_beta = beta;
        proj *= SCALE;
        if proj > TURN_DEAD_BAND {
            beta -= TRACK_TURN_RATE.min((TURN_GAIN * proj).abs());
        }
        if proj < -TURN_DEAD_BAND {
            beta += TRACK_TURN_RATE.min((TURN_GAIN * proj).abs());
        }
        x += p1x * TRACK_DETAIL_STEP;
        y += p1y * TRACK_DETAIL_STEP;
        points.push(TrackPoint {
            alpha,
            beta: prev_beta * 0.5 + beta * 0.5,
            x,
            y,
        });
        if laps > TRAVERSAL_LAPS {
            break;
        }
        budget -= 1;
        if budget == 0 {
            break;
        }
    }
    points
}

/// The indices (i1, i2) of the last two start-line crossings, scanning backwards (§3.3), or
/// `None` when the traversal crossed fewer than twice.
pub(crate) fn lap_bounds(traversal: &[TrackPoint]) -> Option<(usize, usize)> {
    let mut i2 = None;
    let mut i = traversal.len();
    loop {
        i = i.checked_sub(1)?;
        if i == 0 {
            return None;
        }
        let passes = traversal[i].alpha > START_ALPHA && traversal[i - 1].alpha <= START_ALPHA;
        if passes {
            match i2 {
                None => i2 = Some(i),
                Some(i2) => return Some((i, i2)),
            }
        }
    }
}

/// §3.3–3.4: one lap of the traversal, or `None` when the attempt fails.
fn lap_from_traversal(traversal: &[TrackPoint]) -> Option<Vec<TrackPoint>> {
    let (i1, i2) = lap_bounds(traversal)?;
    let lap = traversal[i1..i2 - 1].to_vec();
    let (first, last) = (lap.first()?, lap.last()?);
    let (dx, dy) = (first.x - last.x, first.y - last.y);
    let glue = ((first.beta.cos() * dx).powi(2) + (first.beta.sin() * dy).powi(2)).sqrt();
    (glue <= TRACK_DETAIL_STEP).then_some(lap)
}

/// The raw traversal of the attempt the generator's next 24 draws give (for the tests that
/// check §3.7's raw length and crossing indices).
#[cfg(test)]
fn raw_traversal(rng: &mut Pcg64) -> Vec<TrackPoint> {
    traverse(&draw_checkpoints(rng))
}

fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// §3.5: curb flags, including the reference's sequential in-place widening whose wrap-around
/// cascades flags set near index 0 further back from N−1.
fn curb_flags(points: &[TrackPoint]) -> Vec<bool> {
    let n = points.len();
    let beta = |i: isize| points[i.rem_euclid(n as isize) as usize].beta;
    let mut flags: Vec<bool> = (0..n as isize)
        .map(|i| {
            let mut good = true;
            let mut side_sum = 0.0;
            for back in 0..BORDER_MIN_COUNT as isize {
                let delta = beta(i - back) - beta(i - back - 1);
                good &= delta.abs() > TRACK_TURN_RATE * 0.2;
                side_sum += sign(delta);
            }
            good && side_sum.abs() == BORDER_MIN_COUNT as f64
        })
        .collect();
    for i in 0..n as isize {
        for back in 0..BORDER_MIN_COUNT as isize {
            let j = (i - back).rem_euclid(n as isize) as usize;
            flags[j] |= flags[i as usize];
        }
    }
    flags
}

/// A point displaced sideways from a centre-line point by `offset` along its right vector.
fn offset_point(p: &TrackPoint, offset: f64) -> [f64; 2] {
    [p.x + offset * p.beta.cos(), p.y + offset * p.beta.sin()]
}

/// §3.6: tile i spans points i−1 (B) and i (A); tile 0 is the closing tile.
fn build_tile(points: &[TrackPoint], i: usize, curb: bool) -> Tile {
    let a = &points[i];
    let b = &points[(i + points.len() - 1) % points.len()];
    let quad = [
        offset_point(a, -TRACK_WIDTH),
        offset_point(a, TRACK_WIDTH),
        offset_point(b, TRACK_WIDTH),
        offset_point(b, -TRACK_WIDTH),
    ];
    let stripe = 0.01 * (i % 3) as f64 * 255.0;
    let curb = curb.then(|| {
        let side = sign(b.beta - a.beta);
        [
            offset_point(a, side * TRACK_WIDTH),
            offset_point(a, side * (TRACK_WIDTH + BORDER)),
            offset_point(b, side * (TRACK_WIDTH + BORDER)),
            offset_point(b, side * TRACK_WIDTH),
        ]
    });
    Tile {
        quad,
        curb,
        curb_colour: if i.is_multiple_of(2) {
            CURB_WHITE
        } else {
            CURB_RED
        },
        stripe,
    }
}

impl Tile {
    /// The tile's colour before any car part touches it, on a road of colour `road`.
    pub fn colour(&self, road: Colour) -> Colour {
        road.map(|c| c + self.stripe)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constants::ROAD_COLOUR;

    fn seeded(seed: u64) -> Track {
        Track::generate(&mut Pcg64::from_seed(seed))
    }

    #[test]
    fn seed_tile_and_curb_counts_match_gymnasium() {
        let expected = [(319, 75), (275, 55), (335, 85), (271, 47), (275, 70)];
        for (seed, &(tiles, curbs)) in expected.iter().enumerate() {
            let track = seeded(seed as u64);
            assert_eq!(
                (track.tile_count(), track.curb_count()),
                (tiles, curbs),
                "seed {seed}"
            );
        }
    }

    #[test]
    fn first_points_match_gymnasium() {
        let cases = [
            (0, [-0.247676, -0.089021, 220.385378, -52.163562]),
            (1, [-0.260353, -0.137442, 217.531477, -54.355579]),
        ];
        for (seed, want) in cases {
            let p = seeded(seed).points[0];
            for (got, want) in [p.alpha, p.beta, p.x, p.y].into_iter().zip(want) {
                assert!((got - want).abs() < 1e-6, "seed {seed}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn raw_traversal_of_seed_zero_matches_gymnasium() {
        let raw = raw_traversal(&mut Pcg64::from_seed(0));
        assert_eq!(raw.len(), 1602);
        assert_eq!(lap_bounds(&raw), Some((1265, 1585)));
    }

    #[test]
    fn tiles_join_their_neighbours() {
        let track = seeded(3);
        let n = track.tile_count();
        for i in 0..n {
            let next = &track.tiles[(i + 1) % n];
            // Tile i+1's B edge is tile i's A edge.
            assert_eq!(next.quad[3], track.tiles[i].quad[0]);
            assert_eq!(next.quad[2], track.tiles[i].quad[1]);
        }
    }

    #[test]
    fn stripes_and_curb_colours_follow_the_index() {
        let track = seeded(0);
        let drawn: Vec<u8> = track.tiles[..3]
            .iter()
            .map(|t| t.colour(ROAD_COLOUR)[0] as u8)
            .collect();
        assert_eq!(drawn, [102, 104, 107]);
        assert_eq!(track.tiles[4].curb_colour, CURB_WHITE);
        assert_eq!(track.tiles[5].curb_colour, CURB_RED);
    }

    #[test]
    fn widening_cascades_across_the_wrap() {
        // A flag at index 1 widens to 0, N−1 and N−2; when the loop reaches i = N−2 it pushes
        // the flag on back to N−5.
        let n = 12;
        let points: Vec<TrackPoint> = (0..n)
            .map(|i| TrackPoint {
                alpha: 0.0,
                // Only points 1 and the three before it (wrapping) turn consistently left.
                beta: match i {
                    1 => 0.4,
                    0 => 0.3,
                    11 => 0.2,
                    10 => 0.1,
                    _ => 0.0,
                },
                x: i as f64,
                y: 0.0,
            })
            .collect();
        let flags = curb_flags(&points);
        let set: Vec<usize> = (0..n).filter(|&i| flags[i]).collect();
        // A one-sided dilation would give {10, 11, 0, 1}; the in-place loop cascades further.
        assert_eq!(set, vec![0, 1, 7, 8, 9, 10, 11]);
    }
}
