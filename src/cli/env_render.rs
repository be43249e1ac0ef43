//! `kerb env render`: frames and animations of scripted policies.
//!
//! ```text
//! kerb env render --seed 0 --steps 60 --scale 4 --out frame.png
//! kerb env render --seed 3 --steps 300 --policy straight --scale 4 --gif episode.gif
//! ```

use std::path::PathBuf;

use anyhow::{Context, bail};

use super::{RenderArgs, RenderPolicy};
use crate::env::picture::{GifRecorder, RgbImage, write_png};
use crate::env::rng::Pcg64;
use crate::env::{Action, CarRacing, EnvOptions, PAPER_ACTION_COUNT, STATE_H, STATE_W};

/// Paper action 4: full gas, no steering, no brake.
const STRAIGHT_GAS: usize = 4;
/// Paper action 10: no controls.
const NO_CONTROLS: usize = 10;
/// Keeps a GIF's frames and PNG side within what the formats and memory allow.
const MAX_SCALE: u32 = 64;

/// Writes the requested PNG and/or GIF.
pub fn render(args: &RenderArgs) -> anyhow::Result<()> {
    if args.out.is_none() && args.gif.is_none() {
        bail!("nothing to write: give --out FILE.png and/or --gif FILE.gif");
    }
    if args.video {
        // The 600×400 frame needs the env's live scene (car pose, tile colours), which
        // CarRacing's public API does not expose yet; only the observation is reachable.
        bail!("--video needs CarRacing to expose its scene; render the 96x96 observation instead");
    }
    if !(1..=MAX_SCALE).contains(&args.scale) {
        bail!(
            "--scale must be between 1 and {MAX_SCALE}, got {}",
            args.scale
        );
    }
    let scale = args.scale as usize;

    let mut env = CarRacing::new(EnvOptions {
        max_episode_steps: None,
        ..EnvOptions::default()
    });
    let mut policy = Policy::new(args.policy, args.seed);
    let mut gif = match &args.gif {
        Some(path) => Some((
            GifRecorder::create(path, STATE_W, STATE_H, scale)
                .with_context(|| format!("Failed to start GIF {}", path.display()))?,
            path,
        )),
        None => None,
    };

    let mut frame = env.reset(args.seed).to_vec();
    let mut taken = 0;
    record(&mut gif, &frame)?;
    while taken < args.steps {
        let step = env
            .step(policy.next_action())
            .context("Failed to step the environment")?;
        if step.observation.len() != frame.len() {
            bail!(
                "the env returned a {}-byte observation",
                step.observation.len()
            );
        }
        frame.copy_from_slice(step.observation);
        taken += 1;
        let done = step.terminated || step.truncated;
        record(&mut gif, &frame)?;
        if done {
            break;
        }
    }

    if let Some((gif, path)) = gif {
        let frames = gif.frames();
        gif.finish().context("Failed to finish the GIF")?;
        println!("wrote {} ({frames} frames at 50 fps)", path.display());
    }
    if let Some(path) = &args.out {
        let image = RgbImage::new(STATE_W, STATE_H, frame)
            .context("Observation has the wrong size")?
            .upscaled(scale);
        write_png(path, image.width(), image.height(), image.pixels())
            .with_context(|| format!("Failed to write {}", path.display()))?;
        println!("wrote {} (frame after {taken} steps)", path.display());
    }
    Ok(())
}

fn record(gif: &mut Option<(GifRecorder, &PathBuf)>, frame: &[u8]) -> anyhow::Result<()> {
    if let Some((gif, _)) = gif {
        gif.push(frame).context("Failed to add a GIF frame")?;
    }
    Ok(())
}

/// A scripted driver for pictures: no controls, seeded random paper actions, or full gas.
struct Policy {
    kind: RenderPolicy,
    rng: Pcg64,
}

impl Policy {
    fn new(kind: RenderPolicy, seed: u64) -> Policy {
        Policy {
            kind,
            rng: Pcg64::from_seed(seed),
        }
    }

    fn next_action(&mut self) -> Action {
        match self.kind {
            RenderPolicy::Noop => Action::Paper(NO_CONTROLS),
            RenderPolicy::Straight => Action::Paper(STRAIGHT_GAS),
            RenderPolicy::Random => {
                Action::Paper(self.rng.below(PAPER_ACTION_COUNT as u32) as usize)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::PAPER_ACTIONS;

    #[test]
    fn policies_pick_the_documented_actions() {
        let controls = |a: Action| a.controls().unwrap();
        let mut noop = Policy::new(RenderPolicy::Noop, 0);
        let c = controls(noop.next_action());
        assert_eq!((c.steer, c.gas, c.brake), (0.0, 0.0, 0.0));
        let mut straight = Policy::new(RenderPolicy::Straight, 0);
        let c = controls(straight.next_action());
        assert_eq!((c.steer, c.gas, c.brake), (0.0, 1.0, 0.0));

        let draws = |seed| {
            let mut p = Policy::new(RenderPolicy::Random, seed);
            (0..200).map(|_| p.next_action()).collect::<Vec<_>>()
        };
        assert_eq!(draws(7), draws(7));
        let seen: std::collections::BTreeSet<usize> = draws(7)
            .into_iter()
            .map(|a| match a {
                Action::Paper(i) => i,
                other => panic!("not a paper action: {other:?}"),
            })
            .collect();
        assert_eq!(seen.len(), PAPER_ACTIONS.len());
    }

    #[test]
    fn bad_arguments_are_refused_before_the_env_runs() {
        let args = |out: Option<&str>, scale: u32, video: bool| RenderArgs {
            seed: 0,
            steps: 1,
            policy: RenderPolicy::Noop,
            scale,
            out: out.map(Into::into),
            gif: None,
            video,
        };
        assert!(render(&args(None, 1, false)).is_err());
        assert!(render(&args(Some("x.png"), 0, false)).is_err());
        assert!(render(&args(Some("x.png"), 1, true)).is_err());
    }
}
