//! Training curves from the trainer's `metrics.csv` (one row per step; `val_l1` filled on the steps a held-out
//! set was measured): the training L1, smoothed, and the validation L1 of one or several runs on one log-scale
//! PNG, and a summary of each curve (best and final validation L1, and the step from which it is flat).
//!
//! The two curves measure different passes: the training L1 is the loss the optimizer saw (dropout, and for
//! ACT the CVAE posterior that reads the target actions), the validation L1 that of inference on held-out
//! episodes (no dropout, latent 0). Drawn with the same bundled font and atomic PNG writing as [`crate::plot`].
//!
//! ```no_run
//! # fn main() -> Result<(), maq_eval::CurveError> {
//! let run = maq_eval::TrainingCurve::read_csv("runs/act/metrics.csv".as_ref(), "act")?;
//! maq_eval::plot_training_curves(&[run], 100, "loss_curves.png".as_ref())?;
//! # Ok(()) }
//! ```

use std::path::Path;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::plot::{fit, query_colour, render_png, rgb, PlotError, FONT};

/// Width and height of the loss-curve plot, in pixels.
pub const CURVES_PLOT_SIZE: (u32, u32) = (900, 460);

#[derive(Debug, thiserror::Error)]
pub enum CurveError {
    #[error("{}: {message}", path.display())]
    Metrics { path: std::path::PathBuf, message: String },
    #[error("no training curves to plot")]
    NoCurves,
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// One run's curves, by step done (a row of step s is the state after s + 1 steps).
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingCurve {
    pub label: String,
    /// The column the training curve comes from: `l1` when the run logged it, else the total `loss`.
    pub train_column: String,
    pub train: Vec<(usize, f64)>,
    /// The validation L1 where it was measured (empty when the run had no held-out set).
    pub val: Vec<(usize, f64)>,
}

/// What a curve says about convergence.
#[derive(Debug, Clone, PartialEq)]
pub struct CurveSummary {
    pub steps: usize,
    /// Mean training value over the last `window` steps.
    pub final_train: f64,
    /// (step, value) of the lowest validation L1.
    pub best_val: Option<(usize, f64)>,
    pub final_val: Option<(usize, f64)>,
    /// The first validated step whose L1 is within the tolerance (relative) of the best.
    pub flat_step: Option<usize>,
}

impl TrainingCurve {
    /// Reads a trainer's `metrics.csv` (header `step,loss,…`; `val_l1`, if present, may be empty).
    pub fn read_csv(path: &Path, label: &str) -> Result<Self, CurveError> {
        let bad = |message: String| CurveError::Metrics { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let mut lines = text.lines();
        let header: Vec<&str> =
            lines.next().ok_or_else(|| bad("empty file: expected a metrics.csv header step,loss,…".into()))?.split(',').collect();
        if header.first() != Some(&"step") {
            return Err(bad(format!("line 1: expected a metrics.csv header starting with 'step', got {}", header.join(","))));
        }
        let column = |name: &str| header.iter().position(|h| *h == name);
        let train_column = if column("l1").is_some() { "l1" } else { "loss" };
        let train_at = column(train_column).ok_or_else(|| bad(format!("no '{train_column}' column (header: {})", header.join(","))))?;
        let val_at = column("val_l1");
        let mut curve =
            TrainingCurve { label: label.to_string(), train_column: train_column.to_string(), train: Vec::new(), val: Vec::new() };
        for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let fields: Vec<&str> = line.split(',').collect();
            if fields.len() != header.len() {
                return Err(bad(format!("line {}: {} fields, the header has {} (a row cut off?)", i + 2, fields.len(), header.len())));
            }
            let number = |at: usize| -> Result<f64, CurveError> {
                let field = fields.get(at).copied().unwrap_or("");
                field.trim().parse::<f64>().map_err(|_| bad(format!("line {}: column {} is '{field}', not a number", i + 2, header[at])))
            };
            let step = fields[0]
                .trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("line {}: step '{}' is not a whole number", i + 2, fields[0])))?
                + 1;
            curve.train.push((step, number(train_at)?));
            if let Some(at) = val_at.filter(|at| fields.get(*at).is_some_and(|f| !f.trim().is_empty())) {
                curve.val.push((step, number(at)?));
            }
        }
        if curve.train.is_empty() {
            return Err(bad("no rows: the run trained no step".into()));
        }
        Ok(curve)
    }

    /// The training curve as a trailing mean over `window` steps (1: the raw values).
    pub fn smoothed_train(&self, window: usize) -> Vec<(usize, f64)> {
        let window = window.max(1);
        let mut sum = 0.0;
        self.train
            .iter()
            .enumerate()
            .map(|(i, (step, v))| {
                sum += v;
                if i >= window {
                    sum -= self.train[i - window].1;
                }
                (*step, sum / (i + 1).min(window) as f64)
            })
            .collect()
    }

    pub fn summary(&self, window: usize, tolerance: f64) -> CurveSummary {
        let tail = &self.train[self.train.len().saturating_sub(window.max(1))..];
        let best_val = self.val.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1));
        CurveSummary {
            steps: self.train.last().map_or(0, |(s, _)| *s),
            final_train: tail.iter().map(|(_, v)| v).sum::<f64>() / tail.len() as f64,
            best_val,
            final_val: self.val.last().copied(),
            flat_step: best_val.and_then(|(_, best)| self.val.iter().find(|(_, v)| *v <= best * (1.0 + tolerance)).map(|(s, _)| *s)),
        }
    }
}

/// `v` with three significant digits, without an exponent for the values a loss takes (0.0447, 0.12, 1.5, 12).
fn significant(v: f64) -> String {
    // The epsilon keeps 10^-1 computed as 0.0999… in its decade.
    let decimals = (2 - (v.abs().log10() + 1e-9).floor() as i64).clamp(0, 8) as usize;
    format!("{v:.decimals$}")
}

/// Lower and upper ends of a log axis that holds every positive value (a decade if there is one value).
fn log_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values.filter(|v| v.is_finite() && *v > 0.0).fold((f64::INFINITY, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    (hi > 0.0).then(|| if hi / lo < 1.5 { (lo / 1.5, hi * 1.5) } else { (lo / 1.1, hi * 1.1) })
}

/// Plots the runs' training curves (trailing mean over `window` steps, thin) and validation L1 (thick, with
/// markers), one colour per run, on a log scale, to `path`. Values that are not positive are left out.
pub fn plot_training_curves(curves: &[TrainingCurve], window: usize, path: &Path) -> Result<(), CurveError> {
    if curves.is_empty() {
        return Err(CurveError::NoCurves);
    }
    let smoothed: Vec<Vec<(usize, f64)>> = curves.iter().map(|c| c.smoothed_train(window)).collect();
    let x1 = curves.iter().filter_map(|c| c.train.last().map(|(s, _)| *s)).max().unwrap_or(1).max(2) as f64;
    let values = smoothed.iter().flatten().map(|(_, v)| *v).chain(curves.iter().flat_map(|c| c.val.iter().map(|(_, v)| *v)));
    let (y0, y1) = log_range(values)
        .ok_or_else(|| CurveError::Metrics { path: path.to_path_buf(), message: "no positive value to draw on a log scale".into() })?;
    let train_names: Vec<&str> = curves.iter().map(|c| c.train_column.as_str()).collect();
    render_png(path, CURVES_PLOT_SIZE, |root| {
        let (plot, legend) = root.split_horizontally(CURVES_PLOT_SIZE.0 - 200);
        let mut chart = ChartBuilder::on(&plot)
            .caption("Training curves", (FONT, 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(62)
            // log10 of the values on a linear axis: ticks evenly spaced in log space, labelled with the values.
            .build_cartesian_2d(0f64..x1, y0.log10()..y1.log10())?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("L1 (normalized actions, log scale)")
            .x_labels(10)
            .y_labels(10)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| significant(10f64.powf(*v)))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .bold_line_style(RGBColor(220, 220, 220))
            .light_line_style(TRANSPARENT)
            .draw()?;
        for (i, (curve, train)) in curves.iter().zip(&smoothed).enumerate() {
            let colour = rgb(query_colour(i));
            chart.draw_series(LineSeries::new(
                train.iter().filter(|(_, v)| *v > 0.0).map(|(s, v)| (*s as f64, v.log10())),
                colour.mix(0.55).stroke_width(1),
            ))?;
            let val: Vec<(f64, f64)> = curve.val.iter().filter(|(_, v)| *v > 0.0).map(|(s, v)| (*s as f64, v.log10())).collect();
            chart.draw_series(LineSeries::new(val.iter().copied(), colour.stroke_width(3)))?;
            chart.draw_series(val.iter().map(|p| Circle::new(*p, 3, colour.filled())))?;
        }
        let font = TextStyle::from((FONT, 13).into_font()).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
        let train_label =
            if train_names.iter().all(|n| *n == "l1") { "training L1".to_string() } else { format!("training {}", train_names.join("/")) };
        legend.draw(&Text::new("runs", (10, 44), TextStyle::from((FONT, 14).into_font()).color(&BLACK)))?;
        for (i, curve) in curves.iter().enumerate().take(16) {
            let y = 70 + i as i32 * 20;
            legend.draw(&PathElement::new(vec![(8, y), (24, y)], rgb(query_colour(i)).stroke_width(3)))?;
            legend.draw(&Text::new(fit(&legend, &curve.label, &font, 165)?, (30, y), font.clone()))?;
        }
        let y = 70 + curves.len().min(16) as i32 * 20 + 16;
        legend.draw(&PathElement::new(vec![(8, y), (24, y)], BLACK.mix(0.55).stroke_width(1)))?;
        let longest = curves.iter().map(|c| c.train.len()).max().unwrap_or(0);
        let mean_of = window.min(longest).max(1);
        legend.draw(&Text::new(fit(&legend, &format!("{train_label}, mean of {mean_of}"), &font, 165)?, (30, y), font.clone()))?;
        if curves.iter().any(|c| !c.val.is_empty()) {
            legend.draw(&PathElement::new(vec![(8, y + 20), (24, y + 20)], BLACK.stroke_width(3)))?;
            legend.draw(&Circle::new((16, y + 20), 3, BLACK.filled()))?;
            legend.draw(&Text::new("validation L1", (30, y + 20), font.clone()))?;
        }
        Ok(())
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> std::path::PathBuf {
        let path = dir.join("metrics.csv");
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn reads_train_and_validation_columns() {
        let dir = tempfile::tempdir().unwrap();
        let csv = "step,loss,l1,kl,lr_factor,grad_norm,seconds,val_l1\n0,2,1.0,1,1,1,0.1,\n1,1.5,0.8,0.7,1,1,0.1,0.9\n2,1,0.6,0.4,1,1,0.1,\n3,1,0.4,0.6,1,1,0.1,0.5\n";
        let c = TrainingCurve::read_csv(&write(dir.path(), csv), "run").unwrap();
        assert_eq!(c.train_column, "l1");
        assert_eq!(c.train, [(1, 1.0), (2, 0.8), (3, 0.6), (4, 0.4)]);
        assert_eq!(c.val, [(2, 0.9), (4, 0.5)]);
        let smooth = c.smoothed_train(2);
        assert_eq!(smooth.iter().map(|(_, v)| (v * 100.0).round() as i64).collect::<Vec<_>>(), [100, 90, 70, 50]);
        let s = c.summary(2, 0.05);
        assert_eq!((s.steps, s.best_val, s.final_val, s.flat_step), (4, Some((4, 0.5)), Some((4, 0.5)), Some(4)));
        assert!((s.final_train - 0.5).abs() < 1e-12);
        // A generous tolerance calls the curve flat from its first validation.
        assert_eq!(c.summary(2, 1.0).flat_step, Some(2));
    }

    #[test]
    fn without_l1_the_total_loss_is_the_training_curve_and_there_is_no_validation() {
        let dir = tempfile::tempdir().unwrap();
        let c = TrainingCurve::read_csv(&write(dir.path(), "step,loss,lr_factor,grad_norm,seconds\n0,3,1,1,0.1\n"), "x").unwrap();
        assert_eq!((c.train_column.as_str(), c.train.as_slice(), c.val.is_empty()), ("loss", &[(1usize, 3.0)][..], true));
        assert_eq!(c.summary(10, 0.05).flat_step, None);
    }

    #[test]
    fn axis_labels_have_three_significant_digits() {
        assert_eq!([0.044_72, 0.123_4, 1.5, 12.34, 10f64.powf(-1.0)].map(significant), ["0.0447", "0.123", "1.50", "12.3", "0.100"]);
    }

    #[test]
    fn bad_files_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let e = TrainingCurve::read_csv(&write(dir.path(), "step,loss\n0,abc\n"), "x").unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("abc"), "{e}");
        let e = TrainingCurve::read_csv(&write(dir.path(), "episode,step\n"), "x").unwrap_err().to_string();
        assert!(e.contains("starting with 'step'"), "{e}");
        let e = TrainingCurve::read_csv(&write(dir.path(), "step,loss\n"), "x").unwrap_err().to_string();
        assert!(e.contains("no rows"), "{e}");
        // A file cut off inside its last row (a copy or a crash mid-write) is refused, not read short.
        let e = TrainingCurve::read_csv(&write(dir.path(), "step,loss,l1\n0,1,0.5\n1,0.9"), "x").unwrap_err().to_string();
        assert!(e.contains("line 3: 2 fields, the header has 3"), "{e}");
        assert!(matches!(plot_training_curves(&[], 10, &dir.path().join("x.png")), Err(CurveError::NoCurves)));
    }

    #[test]
    fn plots_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let rows: String = (0..300)
            .map(|s| {
                format!(
                    "{s},1,{},0.1{}\n",
                    1.0 / (1.0 + s as f64 / 50.0),
                    if s % 100 == 99 { format!(",{}", 0.5 / (1.0 + s as f64 / 100.0)) } else { ",".into() }
                )
            })
            .collect();
        let c = TrainingCurve::read_csv(&write(dir.path(), &format!("step,loss,l1,seconds,val_l1\n{rows}")), "seed 0").unwrap();
        assert_eq!(c.val.len(), 3);
        let png = dir.path().join("curves.png");
        plot_training_curves(&[c.clone(), TrainingCurve { label: "seed 1".into(), ..c }], 20, &png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), CURVES_PLOT_SIZE);
        // The first run's colour is drawn somewhere (its validation line).
        let (r, g, b) = query_colour(0);
        assert!(img.pixels().any(|p| p.0 == [r, g, b]), "no pixel in the first run's colour");
    }
}
