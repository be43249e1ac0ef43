//! The generated track of seed 0 against Gymnasium's own, point by point.

mod render_common;

use kerb_env::{Pcg64, Track};

/// Parses `idx,alpha,beta,x,y` rows.
fn golden_rows() -> Vec<[f64; 5]> {
    let path = render_common::reference_dir().join("gym_track_seed0.csv");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("golden track {}: {e}", path.display()));
    text.lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let v: Vec<f64> = line.split(',').map(|f| f.trim().parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3], v[4]]
        })
        .collect()
}

#[test]
fn seed_zero_matches_gymnasium_at_every_point() {
    let rows = golden_rows();
    let track = Track::generate(&mut Pcg64::from_seed(0));
    assert_eq!(track.points.len(), rows.len());
    assert_eq!(track.attempts, 1);
    let mut worst = 0.0_f64;
    for (p, row) in track.points.iter().zip(&rows) {
        for (got, want) in [p.alpha, p.beta, p.x, p.y].into_iter().zip(&row[1..]) {
            worst = worst.max((got - want).abs());
        }
    }
    // The CSV carries 9 decimals, so 1e-9 is its rounding plus a hair.
    assert!(worst < 1e-9 + 5e-10, "worst deviation {worst}");
}

#[test]
fn tracks_of_several_seeds_are_plausible() {
    let mut rng = Pcg64::from_seed(11);
    for _ in 0..5 {
        let track = Track::generate(&mut rng);
        let n = track.tile_count();
        assert!((200..=420).contains(&n), "N = {n}");
        // Every tile except the closing one is one detail step long.
        let len = track.length();
        assert!(len > 3.5 * (n - 1) as f64 && len < 3.5 * n as f64 + 10.0);
        let max = track
            .points
            .iter()
            .map(|p| p.x.abs().max(p.y.abs()))
            .fold(0.0, f64::max);
        assert!(max < 300.0);
    }
}
