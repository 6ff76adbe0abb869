//! Routing plots: the PNG files are decoded and checked for what a reader would look for.

use std::collections::HashSet;
use std::path::Path;

use maq_eval::plot::{GATES_PLOT_SIZE, USAGE_PLOT_MIN_HEIGHT, USAGE_PLOT_WIDTH};
use maq_eval::{
    heat_colour, plot_gates_over_time, plot_query_usage, plot_routing, query_colour, query_usage, stage_colour, PlotError, RoutingTrace,
    TraceRow,
};

const STAGES: [&str; 3] = ["reach", "grasp", "insert"];

/// Two tasks × two episodes (numbered 0..4 across tasks), N = 4 queries, 60 steps each, a chunk every 2 steps.
/// Query `dominant` holds 0.7 throughout; the other three share 0.3, one of them (by stage) taking most of it.
fn synthetic(dominant: usize, with_stages: bool) -> RoutingTrace {
    let mut trace = RoutingTrace::default();
    for (episode, task) in [(0, "insertion"), (1, "insertion"), (2, "transfer cube"), (3, "transfer cube")] {
        for step in (0..60).step_by(2) {
            let stage = step / 20;
            let others: Vec<usize> = (0..4).filter(|q| *q != dominant).collect();
            let mut gates = vec![0.02f32; 4];
            gates[dominant] = 0.7;
            gates[others[stage]] = 0.26;
            let stage = with_stages.then(|| STAGES[stage].to_string());
            trace.push(TraceRow { episode, step, task: task.into(), stage, gates });
        }
    }
    trace
}

fn rgb_pixels(path: &Path) -> image::RgbImage {
    image::open(path).unwrap_or_else(|e| panic!("{}: not a readable image: {e}", path.display())).to_rgb8()
}

fn distinct_colours(img: &image::RgbImage) -> usize {
    img.pixels().map(|p| p.0).collect::<HashSet<_>>().len()
}

/// Pixels of exactly `colour` as (x, y).
fn pixels_of(img: &image::RgbImage, colour: (u8, u8, u8)) -> Vec<(u32, u32)> {
    img.enumerate_pixels().filter(|(_, _, p)| p.0 == [colour.0, colour.1, colour.2]).map(|(x, y, _)| (x, y)).collect()
}

#[test]
fn gates_over_time_draw_a_constant_high_gate_high_and_the_stages_above() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep0.png");
    plot_gates_over_time(&synthetic(0, true), 0, None, &path).unwrap();
    let img = rgb_pixels(&path);
    assert_eq!(img.dimensions(), GATES_PLOT_SIZE);
    assert!(distinct_colours(&img) > 50, "a near-blank plot: {} colours", distinct_colours(&img));

    // Query 0's line (gate 0.7 throughout) lies in the upper part of the plot area; the legend panel on the
    // right (last 170 px) also carries the colour, so only the plot area is searched.
    let (w, h) = img.dimensions();
    let line: Vec<_> = pixels_of(&img, query_colour(0)).into_iter().filter(|(x, _)| *x < w - 170).collect();
    assert!(line.len() > 500, "query 0's line is missing: {} pixels", line.len());
    let (y_min, y_max) = (line.iter().map(|p| p.1).min().unwrap(), line.iter().map(|p| p.1).max().unwrap());
    assert!(y_max < h / 2, "query 0's line spans y {y_min}..{y_max} of {h}: not in the upper half");
    assert!(y_max - y_min < 12, "a constant gate draws a flat line, not y {y_min}..{y_max}");
    // The low gates (0.02 most of the time) draw in the lower part.
    let low: Vec<_> = pixels_of(&img, query_colour(3)).into_iter().filter(|(x, _)| *x < w - 170).collect();
    assert!(low.iter().filter(|p| p.1 > h * 2 / 3).count() > low.len() / 2, "query 3 is mostly near zero");

    // Stage strip: the first stage's colour sits along the top of the plot area, and is absent without labels.
    let strip = pixels_of(&img, stage_colour(0));
    assert!(strip.len() > 500 && strip.iter().all(|p| p.1 < h / 4), "stage strip: {} pixels", strip.len());
    let bare = dir.path().join("bare.png");
    plot_gates_over_time(&synthetic(0, false), 0, None, &bare).unwrap();
    assert!(pixels_of(&rgb_pixels(&bare), stage_colour(0)).is_empty());
}

/// x of the median pixel of the hottest heat-map colour.
fn hottest_column(dominant: usize, dir: &Path) -> u32 {
    let path = dir.join(format!("usage{dominant}.png"));
    plot_query_usage(&synthetic(dominant, true), None, &path).unwrap();
    let img = rgb_pixels(&path);
    assert_eq!(img.dimensions(), (USAGE_PLOT_WIDTH, USAGE_PLOT_MIN_HEIGHT));
    assert!(distinct_colours(&img) > 50, "a near-blank heat map");
    let mut xs: Vec<u32> = pixels_of(&img, heat_colour(1.0)).into_iter().map(|p| p.0).collect();
    assert!(xs.len() > 1000, "the hottest cells are missing: {} pixels", xs.len());
    xs.sort_unstable();
    xs[xs.len() / 2]
}

#[test]
fn heat_map_is_hottest_in_the_dominant_querys_column() {
    let dir = tempfile::tempdir().unwrap();
    let usage = query_usage(&synthetic(2, true)).unwrap();
    assert_eq!(usage.by_task.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), ["insertion", "transfer cube"]);
    assert_eq!(usage.by_stage.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(), STAGES);
    assert!((usage.by_task[0].mean_gates[2] - 0.7).abs() < 1e-6 && usage.by_task[0].chunks == 60);
    // The hottest colour moves one column to the right with the dominant query (columns share the width).
    let xs: Vec<u32> = (0..4).map(|q| hottest_column(q, dir.path())).collect();
    assert!(xs.windows(2).all(|w| w[1] > w[0] + 60), "hottest columns at x = {xs:?}");
}

#[test]
fn plot_routing_writes_the_usage_map_and_the_first_episodes_of_each_task() {
    let dir = tempfile::tempdir().unwrap();
    let names: Vec<String> = ["hold", "reach", "grasp", "insert"].map(String::from).to_vec();
    let paths = plot_routing(&synthetic(0, true), Some(&names), &dir.path().join("plots"), 1).unwrap();
    let files: Vec<String> = paths.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(files, ["query_usage.png", "gates_insertion_ep0.png", "gates_transfer_cube_ep2.png"]);
    for p in &paths {
        assert!(distinct_colours(&rgb_pixels(p)) > 50, "{} looks blank", p.display());
    }
    assert_eq!(plot_routing(&synthetic(0, true), None, dir.path(), 5).unwrap().len(), 5, "all 4 episodes + the map");
}

#[test]
fn episodes_numbered_per_task_are_plotted_per_task() {
    let mut trace = synthetic(0, true);
    for r in &mut trace.rows {
        r.episode %= 2;
    }
    let dir = tempfile::tempdir().unwrap();
    let err = plot_gates_over_time(&trace, 0, None, &dir.path().join("x.png")).unwrap_err();
    assert!(matches!(err, PlotError::AmbiguousEpisode { episode: 0, .. }), "{err}");
    assert!(err.to_string().contains("insertion, transfer cube"), "{err}");
    let paths = plot_routing(&trace, None, dir.path(), 2).unwrap();
    assert_eq!(paths.len(), 5, "{paths:?}");
}

#[test]
fn bad_requests_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.png");
    let trace = synthetic(0, true);

    let err = plot_gates_over_time(&trace, 9, None, &out).unwrap_err();
    assert!(matches!(err, PlotError::UnknownEpisode { episode: 9, .. }));
    assert_eq!(err.to_string(), "episode 9 is not in the routing trace (its episodes: 0, 1, 2, 3)");

    let mut ragged = trace.clone();
    ragged.rows[7].gates.push(0.0);
    let err = plot_query_usage(&ragged, None, &out).unwrap_err();
    assert!(matches!(err, PlotError::GateCount { row: 7, expected: 4, got: 5, .. }), "{err}");
    assert!(plot_gates_over_time(&ragged, 0, None, &out).is_err() && plot_routing(&ragged, None, dir.path(), 1).is_err());

    let mut nan = trace.clone();
    nan.rows[3].gates[1] = f32::NAN;
    assert!(matches!(plot_query_usage(&nan, None, &out), Err(PlotError::NonFiniteGate { row: 3, query: 1, .. })));

    let err = plot_query_usage(&RoutingTrace::default(), None, &out).unwrap_err();
    assert!(matches!(err, PlotError::EmptyTrace), "{err}");

    let three: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
    let err = plot_routing(&trace, Some(&three), dir.path(), 1).unwrap_err();
    assert_eq!(err.to_string(), "3 query names given for 4 queries");

    // A path under a regular file cannot be written: the error names the path.
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let err = plot_query_usage(&trace, None, &file.join("usage.png")).unwrap_err();
    assert!(matches!(err, PlotError::Write(_)) && err.to_string().contains("a-file"), "{err}");
    assert!(!out.exists(), "no file is written for a rejected request");
}
