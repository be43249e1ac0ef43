//! The scene's road, background and grass colours: Gymnasium's defaults, or, under
//! `domain_randomize`, drawn at each reset from the env's generator before the track (so a
//! randomised reset of a seed has another track than a plain one, as in Gymnasium).

use crate::constants::{BACKGROUND_COLOUR, Colour, GRASS_COLOUR, ROAD_COLOUR};
use crate::rng::{NumpyIntegers, Pcg64};

/// The colours an episode is drawn in.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneColours {
    /// The road (each tile adds its stripe until touched).
    pub road: Colour,
    /// The playfield's background.
    pub background: Colour,
    /// The grass squares.
    pub grass: Colour,
}

impl SceneColours {
    /// Gymnasium's colours without domain randomisation.
    pub const DEFAULT: SceneColours = SceneColours {
        road: ROAD_COLOUR,
        background: BACKGROUND_COLOUR,
        grass: GRASS_COLOUR,
    };

    /// Gymnasium's `_reinit_colors(True)`: the road and the background each three uniform
    /// draws in [0, 210), the grass the background with 20 added to one channel drawn by
    /// `integers(3)`.
    pub fn draw(rng: &mut NumpyIntegers) -> SceneColours {
        let road = three_channels(rng.stream());
        let background = three_channels(rng.stream());
        let mut grass = background;
        grass[rng.integers(3) as usize] += 20.0;
        SceneColours {
            road,
            background,
            grass,
        }
    }
}

impl Default for SceneColours {
    fn default() -> Self {
        SceneColours::DEFAULT
    }
}

/// NumPy's `uniform(0, 210, size=3)`.
fn three_channels(rng: &mut Pcg64) -> Colour {
    [0; 3].map(|_| rng.uniform(0.0, 210.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawn_colours_are_in_range_and_the_grass_is_the_background_lifted_on_one_channel() {
        let mut rng = NumpyIntegers::new(Pcg64::from_seed(3));
        for _ in 0..100 {
            let c = SceneColours::draw(&mut rng);
            assert!(
                c.road
                    .iter()
                    .chain(&c.background)
                    .all(|v| (0.0..210.0).contains(v))
            );
            let lifted: Vec<f64> = (0..3).map(|k| c.grass[k] - c.background[k]).collect();
            assert_eq!(
                lifted.iter().filter(|d| **d == 0.0).count(),
                2,
                "{lifted:?}"
            );
            assert!(lifted.iter().any(|d| (d - 20.0).abs() < 1e-9), "{lifted:?}");
        }
    }
}
