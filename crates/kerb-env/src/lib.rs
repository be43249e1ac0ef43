//! The CarRacing task: Gymnasium's `CarRacing-v3`, seed for seed, on rapier2d physics with a
//! direct 96×96 rasteriser.
//!
//! ```no_run
//! use kerb_env::{Action, CarRacing, EnvOptions};
//! let mut env = CarRacing::new(EnvOptions::default());
//! let first_frame = env.reset(0).to_vec();
//! let step = env.step(Action::Paper(4)).unwrap();
//! println!("{} {} {}", first_frame.len(), step.reward, step.info.tiles_visited);
//! ```

// The modules are private: what other crates use is re-exported below, and nothing else.
mod actions;
mod car;
mod colours;
mod constants;
mod picture;
mod render;
mod rng;
mod simd;
mod tiles;
mod track;
mod track_sets;

// The task: actions, options and the env itself (defined in this file), its tracks and colours.
pub use actions::{Action, ActionError, Controls, PAPER_ACTION_COUNT, PAPER_ACTIONS};
pub use car::WheelPlacement;
pub use colours::SceneColours;
pub use constants::{
    Colour, FRAME_BYTES, MAX_EPISODE_STEPS, STATE_H, STATE_W, VIDEO_H, VIDEO_W, WINDOW_H, WINDOW_W,
};
pub use track::{Tile, Track, TrackPoint};
pub use track_sets::{
    HELDOUT_TRACK_SEED, TEST_TRACK_SEED, TrackSet, TrackSetError, VALIDATION_TRACK_SEED,
};
// Drawing a scene at any size, and the PNG and GIF files made from frames.
pub use picture::{GifRecorder, PictureError, RgbImage, read_png, write_png};
pub use render::{
    CarView, Pose, RenderError, Renderer, RoadPolygon, Scene, WheelView, render_frame,
    render_observation,
};
// NumPy's generator, which kerb-agent also seeds its own draws from.
pub use rng::{NumpyIntegers, Pcg64, Pcg64State};
/// Runs a closure compiled for the widest vector extension this CPU has (AVX-512, or AVX2 and
/// FMA), with the same arithmetic on every path: the rasteriser's loops and kerb-agent's
/// Q-network kernels run inside it.
pub use simd::fast as simd_fast;
pub use simd::has_avx512;

use car::Car;
use constants::{
    FRICTION_LIMIT, GRASS_FRICTION_FACTOR, OFF_PLAYFIELD_REWARD, PLAYFIELD, STEP_PENALTY,
    TRACK_REWARD,
};
use thiserror::Error;
use tiles::TileField;

/// When an episode counts as a finished lap.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(rename_all = "kebab-case")]
pub enum LapRule {
    /// The reference behaviour (spec §5.6): the lap check never fires, so an episode ends
    /// only when every tile is visited.
    #[default]
    Reference,
    /// The fixed rule (Gymnasium PR #1670): touching tile 0 with more than
    /// `lap_complete_percent` of the tiles visited finishes the lap.
    Fixed,
}

/// How the environment is built.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvOptions {
    /// Truncate after this many agent steps (Gymnasium's TimeLimit, 1000); `None` for no limit
    /// (the seed code's `.env`).
    pub max_episode_steps: Option<u32>,
    /// Lap completion rule.
    pub lap_rule: LapRule,
    /// Visited fraction the fixed lap rule needs.
    pub lap_complete_percent: f64,
    /// Render the observation every step (turn off for physics-only rollouts).
    pub render_observation: bool,
    /// Where the wheels start (the reference's unrotated placement by default).
    pub wheel_placement: WheelPlacement,
    /// Gymnasium's `domain_randomize`: each reset draws new road, background and grass
    /// colours from the env's generator before the track ([`SceneColours::draw`]), unless the
    /// reset keeps them ([`CarRacing::reset_with`]).
    pub domain_randomize: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            max_episode_steps: Some(constants::MAX_EPISODE_STEPS),
            lap_rule: LapRule::Reference,
            lap_complete_percent: constants::LAP_COMPLETE_PERCENT,
            render_observation: true,
            wheel_placement: WheelPlacement::Reference,
            domain_randomize: false,
        }
    }
}

/// What `step` reports besides the observation and reward.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepInfo {
    /// Tiles visited so far this episode (2 right after reset).
    pub tiles_visited: usize,
    /// Tiles on this track (N).
    pub total_tiles: usize,
    /// |hull linear velocity| in units/s.
    pub speed: f64,
    /// True when no wheel touches a road tile.
    pub on_grass: bool,
    /// Agent steps taken this episode.
    pub steps: u32,
    /// On termination: whether the lap was finished (false when the car left the playfield).
    pub lap_finished: Option<bool>,
}

/// One step's outcome. The observation borrows the env's frame buffer.
#[derive(Debug)]
pub struct Step<'a> {
    /// The 96×96 RGB frame after this step (H×W×3).
    pub observation: &'a [u8],
    /// This step's reward.
    pub reward: f64,
    /// Every tile visited (or lap finished), or the car left the playfield.
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
    /// Counters and car state.
    pub info: StepInfo,
}

/// One step's outcome without its observation ([`CarRacing::advance`]): the frame is drawn
/// only when asked for ([`CarRacing::observe`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Advance {
    /// This step's reward.
    pub reward: f64,
    /// Every tile visited (or lap finished), or the car left the playfield.
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
    /// Counters and car state.
    pub info: StepInfo,
}

/// Errors from the environment's API.
#[derive(Debug, Error, PartialEq)]
pub enum EnvError {
    /// The action was refused.
    #[error(transparent)]
    Action(#[from] ActionError),
    /// `step` was called before the first `reset`.
    #[error("step called before reset")]
    NotReset,
}

/// One episode's world: the track, its tiles and their live colours, the car, and the reward
/// bookkeeping of spec §5.
struct Episode {
    track: Track,
    field: TileField,
    /// Tiles and curbs in draw order (tile 0, curb 0, tile 1, …), with live colours.
    road: Vec<RoadPolygon>,
    /// Index of tile i in `road`, so recolouring is one store.
    tile_draw_index: Vec<usize>,
    visited: Vec<bool>,
    visited_count: usize,
    /// Tiles each wheel touched at the last contact update (sorted).
    wheel_tiles: [Vec<u32>; 4],
    car: Car,
    /// Gymnasium's `env.reward`: the running score shown in the HUD.
    reward: f64,
    prev_reward: f64,
    /// Sum of the rewards `step` returned this episode.
    episode_return: f64,
    time: f64,
    steps: u32,
    new_lap: bool,
    lap_rule: LapRule,
    lap_complete_percent: f64,
    /// Scratch buffer for overlap queries.
    touched: Vec<u32>,
    colours: SceneColours,
}

impl Episode {
    fn new(track: Track, options: &EnvOptions, colours: SceneColours) -> Episode {
        let mut road = Vec::with_capacity(track.tile_count() + track.curb_count());
        let mut tile_draw_index = Vec::with_capacity(track.tile_count());
        for tile in &track.tiles {
            tile_draw_index.push(road.len());
            road.push(RoadPolygon::new(tile.quad, tile.colour(colours.road)));
            if let Some(curb) = tile.curb {
                road.push(RoadPolygon::new(curb, tile.curb_colour));
            }
        }
        let start = track.points[0];
        let n = track.tile_count();
        Episode {
            field: TileField::new(track.tiles.iter().map(|t| &t.quad)),
            car: Car::new(start.x, start.y, start.beta, options.wheel_placement),
            track,
            road,
            tile_draw_index,
            visited: vec![false; n],
            visited_count: 0,
            wheel_tiles: Default::default(),
            reward: 0.0,
            prev_reward: 0.0,
            episode_return: 0.0,
            time: 0.0,
            steps: 0,
            new_lap: false,
            lap_rule: options.lap_rule,
            lap_complete_percent: options.lap_complete_percent,
            touched: Vec::with_capacity(16),
            colours,
        }
    }

    fn friction_limits(&self) -> [f64; 4] {
        self.wheel_tiles.each_ref().map(|tiles| {
            if tiles.is_empty() {
                FRICTION_LIMIT * GRASS_FRICTION_FACTOR
            } else {
                FRICTION_LIMIT
            }
        })
    }

    /// Any begin or end contact with a car part strips the tile's stripe (spec §5.3). A tile
    /// can only end a contact it began, so recolouring on every overlap is the same.
    fn recolour(&mut self, tile: usize) {
        self.road[self.tile_draw_index[tile]].colour = self.colours.road;
    }

    /// A wheel began touching `tile` (spec §5.2 and the lap rules of §5.6).
    fn begin_wheel_contact(&mut self, tile: usize) {
        let fraction_done = |e: &Episode| e.visited_count as f64 / e.visited.len() as f64;
        if !self.visited[tile] {
            self.visited[tile] = true;
            self.reward += TRACK_REWARD / self.visited.len() as f64;
            self.visited_count += 1;
            if self.lap_rule == LapRule::Reference
                && tile == 0
                && fraction_done(self) > self.lap_complete_percent
            {
                self.new_lap = true;
            }
        }
        if self.lap_rule == LapRule::Fixed
            && tile == 0
            && fraction_done(self) > self.lap_complete_percent
        {
            self.new_lap = true;
        }
    }

    /// The contact update Box2D runs at the start of a step, on the current poses (§5.1).
    fn update_contacts(&mut self) {
        for part in self.car.hull_parts_world() {
            self.touched.clear();
            self.field.touching(part.points(), &mut self.touched);
            for k in 0..self.touched.len() {
                self.recolour(self.touched[k] as usize);
            }
        }
        for wheel in 0..4 {
            let mut now = std::mem::take(&mut self.touched);
            now.clear();
            self.field.touching(&self.car.wheel_world(wheel), &mut now);
            let before = std::mem::replace(&mut self.wheel_tiles[wheel], now);
            for k in 0..self.wheel_tiles[wheel].len() {
                let tile = self.wheel_tiles[wheel][k] as usize;
                self.recolour(tile);
                if before.binary_search(&(tile as u32)).is_err() {
                    self.begin_wheel_contact(tile);
                }
            }
            for &tile in &before {
                if self.wheel_tiles[wheel].binary_search(&tile).is_err() {
                    self.recolour(tile as usize);
                }
            }
            self.touched = before;
        }
    }

    /// Car update, contact update, integration: one physics step in the reference's order.
    fn physics_step(&mut self) {
        self.car.update(self.friction_limits());
        self.update_contacts();
        self.car.step_physics();
        self.time += constants::DT;
    }

    fn scene(&self) -> Scene<'_> {
        Scene {
            road: &self.road,
            background: self.colours.background,
            grass: self.colours.grass,
            car: self.car.view(),
            time: self.time,
            score: self.reward,
        }
    }

    fn off_playfield(&self) -> bool {
        let hull = self.car.hull_pose();
        hull.x.abs() > PLAYFIELD || hull.y.abs() > PLAYFIELD
    }

    fn info(&self, lap_finished: Option<bool>) -> StepInfo {
        StepInfo {
            tiles_visited: self.visited_count,
            total_tiles: self.visited.len(),
            speed: self.car.speed(),
            on_grass: self.wheel_tiles.iter().all(Vec::is_empty),
            steps: self.steps,
            lap_finished,
        }
    }
}

/// The CarRacing environment. Cheap to create and `Send`, so each worker thread can own one.
pub struct CarRacing {
    options: EnvOptions,
    /// The env's `np_random`: doubles for the tracks, integers for the colours.
    rng: NumpyIntegers,
    /// The colours of the next episode, kept between resets that do not draw new ones.
    colours: SceneColours,
    episode: Option<Episode>,
    frame: Vec<u8>,
    /// Whether `frame` shows the current state (false after an [`CarRacing::advance`]).
    frame_current: bool,
}

impl CarRacing {
    /// Creates an environment; call [`CarRacing::reset`] before stepping.
    pub fn new(options: EnvOptions) -> Self {
        CarRacing {
            options,
            rng: NumpyIntegers::new(Pcg64::from_seed(0)),
            colours: SceneColours::DEFAULT,
            episode: None,
            frame: vec![0; FRAME_BYTES],
            frame_current: false,
        }
    }

    /// The options it was built with.
    pub fn options(&self) -> &EnvOptions {
        &self.options
    }

    /// The colours of the current episode (of the next one, before the first reset).
    pub fn colours(&self) -> SceneColours {
        self.colours
    }

    /// Starts an episode on the track of `seed` (the same track as Gymnasium's
    /// `reset(seed=seed)`) and returns the first observation.
    pub fn reset(&mut self, seed: u64) -> &[u8] {
        self.reset_with(Some(seed), true)
    }

    /// Starts an episode on the next track of the current random stream, as Gymnasium's
    /// `reset()` without a seed (the stream of a fresh env is that of seed 0).
    pub fn reset_continue(&mut self) -> &[u8] {
        self.reset_with(None, true)
    }

    /// Gymnasium's `reset(seed=seed, options={"randomize": randomize})`: the stream of `seed`
    /// (or the current one), and under `domain_randomize` new colours drawn from it first
    /// when `randomize`, else the colours of the last episode (Gymnasium's defaults before
    /// any were drawn: Gymnasium's own first colours come from an unseeded generator, which
    /// no seed reproduces). Without `domain_randomize`, `randomize` changes nothing.
    pub fn reset_with(&mut self, seed: Option<u64>, randomize: bool) -> &[u8] {
        if let Some(seed) = seed {
            self.rng = NumpyIntegers::new(Pcg64::from_seed(seed));
        }
        if self.options.domain_randomize && randomize {
            self.colours = SceneColours::draw(&mut self.rng);
        }
        let track = Track::generate(self.rng.stream());
        let mut episode = Episode::new(track, &self.options, self.colours);
        // The reset step (spec §6.1): physics without controls, no reward paid, no checks.
        episode.physics_step();
        self.episode = Some(episode);
        self.render();
        &self.frame
    }

    fn render(&mut self) {
        if let (true, Some(episode)) = (self.options.render_observation, &self.episode) {
            render::render_observation(&episode.scene(), &mut self.frame);
            self.frame_current = true;
        }
    }

    /// Advances one physics step (1/50 s) with the given action.
    pub fn step(&mut self, action: Action) -> Result<Step<'_>, EnvError> {
        let Advance {
            reward,
            terminated,
            truncated,
            info,
        } = self.advance(action)?;
        self.render();
        Ok(Step {
            observation: &self.frame,
            reward,
            terminated,
            truncated,
            info,
        })
    }

    /// [`CarRacing::step`] without drawing the observation: the frame is a pure function of
    /// the state, so a caller that holds an action for several steps and looks only at the
    /// last frame draws that one with [`CarRacing::observe`] and gets the same pixels, having
    /// skipped most of a step's cost on every other.
    pub fn advance(&mut self, action: Action) -> Result<Advance, EnvError> {
        let controls = action.controls()?;
        let episode = self.episode.as_mut().ok_or(EnvError::NotReset)?;
        episode.car.steer(-controls.steer);
        episode.car.gas(controls.gas);
        episode.car.brake(controls.brake);
        episode.physics_step();
        episode.steps += 1;
        episode.reward -= STEP_PENALTY;
        let mut reward = episode.reward - episode.prev_reward;
        episode.prev_reward = episode.reward;
        let mut terminated = false;
        let mut lap_finished = None;
        if episode.visited_count == episode.visited.len() || episode.new_lap {
            terminated = true;
            lap_finished = Some(true);
        }
        if episode.off_playfield() {
            terminated = true;
            lap_finished = Some(false);
            reward = OFF_PLAYFIELD_REWARD;
        }
        episode.episode_return += reward;
        let truncated = self
            .options
            .max_episode_steps
            .is_some_and(|limit| episode.steps >= limit);
        let info = episode.info(lap_finished);
        self.frame_current = false;
        Ok(Advance {
            reward,
            terminated,
            truncated,
            info,
        })
    }

    /// The observation of the current state, drawn now if an [`CarRacing::advance`] left it
    /// behind (with `render_observation` off, the last frame drawn, as
    /// [`CarRacing::observation`]).
    pub fn observe(&mut self) -> &[u8] {
        if !self.frame_current {
            self.render();
        }
        &self.frame
    }

    fn episode(&self) -> Result<&Episode, EnvError> {
        self.episode.as_ref().ok_or(EnvError::NotReset)
    }

    /// The current track.
    pub fn track(&self) -> Result<&Track, EnvError> {
        Ok(&self.episode()?.track)
    }

    /// The car as the renderer draws it.
    pub fn car_view(&self) -> Result<CarView, EnvError> {
        Ok(self.episode()?.car.view())
    }

    /// Everything the current frame shows (draw list with live colours, car, time, score).
    pub fn scene(&self) -> Result<Scene<'_>, EnvError> {
        Ok(self.episode()?.scene())
    }

    /// Sum of the rewards `step` returned this episode (the reset step's tiles are paid in the
    /// first step, so they are in here once that step is taken).
    pub fn episode_return(&self) -> f64 {
        self.episode.as_ref().map_or(0.0, |e| e.episode_return)
    }

    /// Gymnasium's running `env.reward` (the HUD score): tile rewards minus 0.1 per step.
    pub fn score(&self) -> f64 {
        self.episode.as_ref().map_or(0.0, |e| e.reward)
    }

    /// The latest observation drawn (all zeros before the first render); after an
    /// [`CarRacing::advance`] that is an earlier state's, until [`CarRacing::observe`].
    pub fn observation(&self) -> &[u8] {
        &self.frame
    }

    /// The counters `step` reports, for the current state.
    pub fn info(&self) -> Result<StepInfo, EnvError> {
        Ok(self.episode()?.info(None))
    }

    /// Whether each tile (in track order) has been visited this episode.
    pub fn visited_tiles(&self) -> Result<&[bool], EnvError> {
        Ok(&self.episode()?.visited)
    }

    /// Tiles each wheel touched at the last contact update (sorted tile indices).
    pub fn wheel_tiles(&self) -> Result<&[Vec<u32>; 4], EnvError> {
        Ok(&self.episode()?.wheel_tiles)
    }

    /// Simulated time since reset, the reset step included (0.02 right after reset).
    pub fn time(&self) -> f64 {
        self.episode.as_ref().map_or(0.0, |e| e.time)
    }

    /// Moves the car rigidly by (dx, dy) and sets every car body's velocity to `velocity`:
    /// for tests that need the car in a particular place (the `test-hooks` feature only).
    #[cfg(feature = "test-hooks")]
    pub fn displace_car(&mut self, dx: f64, dy: f64, velocity: [f64; 2]) -> Result<(), EnvError> {
        let episode = self.episode.as_mut().ok_or(EnvError::NotReset)?;
        episode.car.teleport(dx, dy, velocity);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn physics_only() -> EnvOptions {
        EnvOptions {
            render_observation: false,
            ..EnvOptions::default()
        }
    }

    fn episode(seed: u64, options: &EnvOptions) -> Episode {
        Episode::new(
            Track::generate(&mut Pcg64::from_seed(seed)),
            options,
            SceneColours::DEFAULT,
        )
    }

    #[test]
    fn visiting_every_tile_pays_one_thousand_once() {
        let mut e = episode(0, &physics_only());
        let n = e.visited.len();
        for tile in (0..n).chain(0..n) {
            e.begin_wheel_contact(tile);
        }
        // N additions of 1000/N in f64: equal to 1000 up to rounding.
        assert!((e.reward - 1000.0).abs() < 1e-9, "{}", e.reward);
        assert_eq!(e.visited_count, n);
        assert!(!e.new_lap, "the reference lap rule never fires");
    }

    #[test]
    fn fixed_lap_rule_fires_on_returning_to_tile_zero() {
        let options = EnvOptions {
            lap_rule: LapRule::Fixed,
            ..physics_only()
        };
        let mut e = episode(0, &options);
        let n = e.visited.len();
        for tile in 0..n - 1 {
            e.begin_wheel_contact(tile);
        }
        assert!(!e.new_lap);
        e.begin_wheel_contact(0);
        assert!(e.new_lap);
    }

    #[test]
    fn draw_list_interleaves_curbs_and_recolours_in_place() {
        let mut e = episode(0, &physics_only());
        assert_eq!(e.road.len(), e.track.tile_count() + e.track.curb_count());
        let with_curb = e.track.tiles.iter().position(|t| t.curb.is_some()).unwrap();
        let at = e.tile_draw_index[with_curb];
        assert_eq!(
            *e.road[at + 1].quad(),
            e.track.tiles[with_curb].curb.unwrap()
        );
        e.recolour(2);
        assert_eq!(e.road[e.tile_draw_index[2]].colour, constants::ROAD_COLOUR);
        assert_ne!(e.road[e.tile_draw_index[1]].colour, constants::ROAD_COLOUR);
    }

    #[test]
    fn env_is_send() {
        fn assert_send<T: Send>() {}
        assert_send::<CarRacing>();
    }

    /// Holding each action for 4 frames and drawing only the last gives, step for step, the
    /// outcomes of drawing every frame, and the drawn frames are the same pixels.
    #[test]
    fn advancing_then_observing_equals_stepping() {
        let (mut drawn, mut deferred) = (
            CarRacing::new(EnvOptions::default()),
            CarRacing::new(EnvOptions::default()),
        );
        assert_eq!(drawn.reset(3), deferred.reset(3));
        for decision in 0..250 {
            // Gas, then a weave that leaves the road, so tiles, grass and turns all show.
            let action = Action::Paper([4, 0, 4, 2, 4, 11][decision % 6]);
            for _ in 0..4 {
                let stepped = drawn.step(action).unwrap();
                let (reward, terminated, truncated, info) = (
                    stepped.reward,
                    stepped.terminated,
                    stepped.truncated,
                    stepped.info,
                );
                let advanced = deferred.advance(action).unwrap();
                assert_eq!(
                    advanced,
                    Advance {
                        reward,
                        terminated,
                        truncated,
                        info
                    }
                );
            }
            assert_ne!(deferred.observation(), drawn.observation(), "{decision}");
            assert_eq!(deferred.observe(), drawn.observation(), "{decision}");
        }
        let info = drawn.info().unwrap();
        assert!(
            info.tiles_visited > 10 && info.on_grass && info.steps == 1000,
            "{info:?}"
        );
    }
}
