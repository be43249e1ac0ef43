//! `kerb env render`: frames and animations of scripted policies.
//!
//! ```text
//! kerb env render --seed 0 --steps 60 --scale 4 --out frame.png
//! kerb env render --seed 3 --steps 300 --policy straight --scale 4 --gif episode.gif
//! ```

use std::path::PathBuf;

use anyhow::{Context, bail};

use super::{RenderArgs, RenderPolicy};
use kerb_env::{
    Action, CarRacing, EnvOptions, GifRecorder, PAPER_ACTION_COUNT, Pcg64, Renderer, RgbImage,
    STATE_H, STATE_W, write_png,
};

/// Paper action 4: full gas, no steering, no brake.
const STRAIGHT_GAS: usize = 4;
/// Paper action 10: no controls.
const NO_CONTROLS: usize = 10;
/// Keeps a GIF's frames and PNG side within what the formats and memory allow.
const MAX_SCALE: u32 = 64;
/// The same limit for the 600×400 frame (2400×1600 at most).
const MAX_VIDEO_SCALE: u32 = 4;

/// Where the pictures come from: the env's own 96×96 observation, or the 600×400 video
/// frame drawn from the env's live scene.
enum FrameSource {
    Observation,
    Video(Box<Renderer>),
}

impl FrameSource {
    fn new(video: bool) -> FrameSource {
        if video {
            FrameSource::Video(Box::new(Renderer::video()))
        } else {
            FrameSource::Observation
        }
    }

    fn size(&self) -> (usize, usize) {
        match self {
            FrameSource::Observation => (STATE_W, STATE_H),
            FrameSource::Video(r) => (r.width(), r.height()),
        }
    }

    /// Copies or draws the current frame into `frame` (sized for [`FrameSource::size`]).
    fn capture(&mut self, env: &CarRacing, frame: &mut [u8]) -> anyhow::Result<()> {
        match self {
            FrameSource::Observation => {
                let observation = env.observation();
                if observation.len() != frame.len() {
                    bail!("the env returned a {}-byte observation", observation.len());
                }
                frame.copy_from_slice(observation);
            }
            FrameSource::Video(renderer) => {
                let scene = env.scene().context("The env has no scene to draw")?;
                renderer
                    .render(&scene, frame)
                    .context("Failed to draw the video frame")?;
            }
        }
        Ok(())
    }
}

/// Writes the requested PNG and/or GIF.
pub(super) fn render(args: &RenderArgs) -> anyhow::Result<()> {
    if args.out.is_none() && args.gif.is_none() {
        bail!("nothing to write: give --out FILE.png and/or --gif FILE.gif");
    }
    let max_scale = if args.video {
        MAX_VIDEO_SCALE
    } else {
        MAX_SCALE
    };
    if !(1..=max_scale).contains(&args.scale) {
        bail!(
            "--scale must be between 1 and {max_scale}, got {}",
            args.scale
        );
    }
    let scale = args.scale as usize;

    let mut env = CarRacing::new(EnvOptions {
        max_episode_steps: None,
        // The video frame is drawn from the scene; the observation would go unused.
        render_observation: !args.video,
        ..EnvOptions::default()
    });
    let mut source = FrameSource::new(args.video);
    let (width, height) = source.size();
    let mut policy = Policy::new(args.policy, args.seed);
    let mut gif = match &args.gif {
        Some(path) => Some((
            GifRecorder::create(path, width, height, scale)
                .with_context(|| format!("Failed to start GIF {}", path.display()))?,
            path,
        )),
        None => None,
    };

    env.reset(args.seed);
    let mut frame = vec![0; width * height * 3];
    source.capture(&env, &mut frame)?;
    let mut taken = 0;
    record(&mut gif, &frame)?;
    while taken < args.steps {
        let step = env
            .step(policy.next_action())
            .context("Failed to step the environment")?;
        let done = step.terminated || step.truncated;
        taken += 1;
        source.capture(&env, &mut frame)?;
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
        let image = RgbImage::new(width, height, frame)
            .context("Frame has the wrong size")?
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
    use kerb_env::PAPER_ACTIONS;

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

    fn args(out: Option<PathBuf>, scale: u32, video: bool) -> RenderArgs {
        RenderArgs {
            seed: 0,
            steps: 1,
            policy: RenderPolicy::Noop,
            scale,
            out,
            gif: None,
            video,
        }
    }

    #[test]
    fn bad_arguments_are_refused_before_the_env_runs() {
        let png = Some(PathBuf::from("x.png"));
        assert!(render(&args(None, 1, false)).is_err());
        assert!(render(&args(png.clone(), 0, false)).is_err());
        assert!(render(&args(png, MAX_VIDEO_SCALE + 1, true)).is_err());
    }

    #[test]
    fn video_writes_the_600x400_frame_and_gif() {
        let dir = tempfile::tempdir().unwrap();
        let (png, gif) = (dir.path().join("v.png"), dir.path().join("v.gif"));
        // Past the one-second zoom-in, so the car is drawn at full size.
        let mut video = args(Some(png.clone()), 2, true);
        video.steps = 60;
        render(&video).unwrap();
        let image = kerb_env::read_png(&png).unwrap();
        assert_eq!((image.width(), image.height()), (1200, 800));
        // The camera keeps the hull upright at the centre column, a quarter of the surface
        // up from the bottom (row 600 of 800); its cabin covers the pixels just below.
        for (r, c) in [(605, 596), (605, 603), (610, 600)] {
            let i = (r * 1200 + c) * 3;
            assert_eq!(&image.pixels()[i..i + 3], &[202, 0, 0], "hull at {r},{c}");
        }
        let short_gif = RenderArgs {
            out: None,
            gif: Some(gif.clone()),
            ..args(None, 1, true)
        };
        render(&short_gif).unwrap();
        assert!(std::fs::metadata(&gif).unwrap().len() > 1000);
    }
}
