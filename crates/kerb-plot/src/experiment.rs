//! An experiment's picture: for each arm, its validation curve (the mean over its seeds at
//! each in-training validation, in a band of the 95 % bootstrap interval over seeds where two
//! or more have one) and, as dots, each run's final score (its policy's mean on the reported
//! tracks) at the episodes the run trained.

use super::{Axis, EVAL, Frame, PlotError, axes, drawing, legend, legend_mark, render_png};
use plotters::prelude::*;

/// One validation of an arm: the mean over the seeds that ran it, and the band around it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandPoint {
    /// Training episodes when it ran.
    pub episode: f64,
    /// Mean over seeds.
    pub mean: f64,
    /// The band's lower end.
    pub low: f64,
    /// The band's upper end.
    pub high: f64,
}

/// One arm's curve and final scores.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmCurve {
    /// Legend text.
    pub label: String,
    /// Its validations, in episode order.
    pub validations: Vec<BandPoint>,
    /// Each run's (episodes trained, final score).
    pub finals: Vec<(f64, f64)>,
}

/// What an experiment's picture shows.
#[derive(Clone, Debug, PartialEq)]
pub struct ExperimentPlot {
    /// Title line.
    pub title: String,
    /// The arms, each in a colour of its own.
    pub arms: Vec<ArmCurve>,
}

impl ExperimentPlot {
    /// The picture as PNG bytes, `WIDTH`×`HEIGHT` RGB.
    pub fn to_png(&self) -> Result<Vec<u8>, PlotError> {
        render_png(|area| self.draw(area))
    }

    fn frame(&self) -> Frame {
        let points = self.arms.iter().flat_map(|arm| {
            let band = arm
                .validations
                .iter()
                .flat_map(|p| [(p.episode, p.low), (p.episode, p.high)]);
            band.chain(arm.finals.iter().copied())
        });
        let (mut x_max, mut lo, mut hi) = (1.0f64, f64::INFINITY, f64::NEG_INFINITY);
        for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
            x_max = x_max.max(x);
            (lo, hi) = (lo.min(y), hi.max(y));
        }
        let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
        Frame {
            x: Axis::covering(0.0, x_max),
            y: Axis::covering(lo, hi),
        }
    }

    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, plotters::coord::Shift>,
    ) -> Result<(), PlotError> {
        let frame = self.frame();
        let mut chart = axes(area, &self.title, &frame)?;
        for (arm, colour) in self.arms.iter().zip(EVAL.iter().cycle()) {
            let colour = *colour;
            let band: Vec<(f64, f64)> = arm
                .validations
                .iter()
                .map(|p| (p.episode, p.low))
                .chain(arm.validations.iter().rev().map(|p| (p.episode, p.high)))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.18))))
                .map_err(drawing)?;
            let means = arm.validations.iter().map(|p| (p.episode, p.mean));
            chart
                .draw_series(LineSeries::new(means, colour.stroke_width(2)))
                .map_err(drawing)?
                .label(arm.label.clone())
                .legend(move |(x, y)| legend_mark(x, y, colour));
            let dots = arm
                .finals
                .iter()
                .map(|&(x, y)| Circle::new((x, y), 5, colour.filled()));
            chart.draw_series(dots).map_err(drawing)?;
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_experiment_picture_is_a_png_of_the_size_and_its_frame_holds_every_point() {
        let plot = ExperimentPlot {
            title: "t".into(),
            arms: vec![ArmCurve {
                label: "a".into(),
                validations: vec![
                    BandPoint {
                        episode: 50.0,
                        mean: -70.0,
                        low: -80.0,
                        high: -60.0,
                    },
                    BandPoint {
                        episode: 100.0,
                        mean: 400.0,
                        low: 300.0,
                        high: 500.0,
                    },
                ],
                finals: vec![(120.0, 910.0)],
            }],
        };
        let frame = plot.frame();
        assert!(frame.x.max >= 120.0 && frame.y.min <= -80.0 && frame.y.max >= 910.0);
        let png = plot.to_png().unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let info = decoder.read_info().unwrap().info().clone();
        assert_eq!((info.width, info.height), (crate::WIDTH, crate::HEIGHT));
    }
}
