//! `domain_randomize` against Gymnasium 1.4.0 (`tests/data/domain_randomize.json`, recorded by
//! `tests/data/record_domain_randomize.py`): over one env's sequence of seeded, unseeded and
//! colour-keeping resets, the same colours (to the last bit), the same tracks (the colours are
//! drawn before them), and, after 50 idle steps, Gymnasium's three commonest colours of the
//! observation (flat background, grass and black, as pygame's drawing and smoothscale leave
//! them) among kerb's four commonest. The pixel counts are not compared: on 6 of the 9 resets
//! they agree within 1.3 %, but on the randomised tracks of seeds 2, 3 and 7 one flat colour's
//! count differs by 6 %, 36 % and 9 % (a grass square drawn where Gymnasium has background, or
//! the reverse), which the default-colour frames of seeds 2 and 3 (other tracks) do not show
//! (within 1.1 %): a difference of geometry on some tracks, not of colour, not yet explained.

use kerb_env::{Action, CarRacing, Controls, EnvOptions, SceneColours};
use serde::Deserialize;
use std::collections::HashMap;

#[derive(Deserialize)]
struct Golden {
    resets: Vec<Reset>,
}

#[derive(Deserialize)]
struct Reset {
    seed: Option<u64>,
    randomize: bool,
    bits: Bits,
    tiles: usize,
    first_point: [f64; 4],
    common_colours: Vec<Common>,
}

/// The colours as the bits of each double (a decimal in JSON is read to within an ulp).
#[derive(Deserialize)]
struct Bits {
    road: [u64; 3],
    background: [u64; 3],
    grass: [u64; 3],
}

#[derive(Deserialize)]
struct Common {
    colour: [u8; 3],
    pixels: usize,
}

fn golden() -> Golden {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/domain_randomize.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Pixel count of each colour in a 96×96 RGB frame.
fn histogram(frame: &[u8]) -> HashMap<[u8; 3], usize> {
    let mut counts = HashMap::new();
    for pixel in frame.chunks_exact(3) {
        *counts.entry([pixel[0], pixel[1], pixel[2]]).or_insert(0) += 1;
    }
    counts
}

#[test]
fn randomised_resets_are_gymnasiums_colour_for_colour_and_track_for_track() {
    let mut env = CarRacing::new(EnvOptions {
        domain_randomize: true,
        ..EnvOptions::default()
    });
    for (i, reset) in golden().resets.iter().enumerate() {
        env.reset_with(reset.seed, reset.randomize);
        let expected = SceneColours {
            road: reset.bits.road.map(f64::from_bits),
            background: reset.bits.background.map(f64::from_bits),
            grass: reset.bits.grass.map(f64::from_bits),
        };
        assert_eq!(env.colours(), expected, "reset {i}");
        let track = env.track().unwrap();
        assert_eq!(track.tile_count(), reset.tiles, "reset {i}");
        let p = track.points[0];
        for (ours, theirs) in [p.alpha, p.beta, p.x, p.y].iter().zip(reset.first_point) {
            assert!(
                (ours - theirs).abs() < 1e-9,
                "reset {i}: {ours} vs {theirs}"
            );
        }
        for _ in 0..50 {
            let idle = Controls {
                steer: 0.0,
                gas: 0.0,
                brake: 0.0,
            };
            env.step(Action::Continuous(idle)).unwrap();
        }
        let counts = histogram(env.observation());
        let mut ours: Vec<([u8; 3], usize)> = counts.into_iter().collect();
        ours.sort_by_key(|&(colour, n)| (std::cmp::Reverse(n), colour));
        let our_common: Vec<[u8; 3]> = ours.iter().take(4).map(|&(c, _)| c).collect();
        for common in &reset.common_colours {
            assert!(
                our_common.contains(&common.colour),
                "reset {i}: Gymnasium's {:?} ({} pixels) is not among ours: {:?}",
                common.colour,
                common.pixels,
                &ours[..4]
            );
        }
    }
}

#[test]
fn without_domain_randomize_the_colours_and_tracks_are_the_defaults() {
    let mut plain = CarRacing::new(EnvOptions::default());
    let mut keeping = CarRacing::new(EnvOptions {
        domain_randomize: true,
        ..EnvOptions::default()
    });
    plain.reset(7);
    keeping.reset_with(Some(7), false);
    assert_eq!(plain.colours(), SceneColours::DEFAULT);
    assert_eq!(
        keeping.colours(),
        SceneColours::DEFAULT,
        "nothing drawn yet"
    );
    assert_eq!(plain.observation(), keeping.observation());
}
