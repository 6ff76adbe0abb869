//! Routing plots as PNG files: the gates of one episode over time (the paper's Figure 4, with the expert's
//! stages as background bands, so one can see whether a query tracks a stage) and a heat map of the mean gate
//! per task (and per stage) and query.
//!
//! Plots are drawn in memory with `plotters` and encoded with `image`; text uses the DejaVu Sans file bundled
//! in `eval/assets/` (registered with plotters' `ab_glyph` support), never a system font, so the same trace
//! gives the same pixels on every machine. Files are written atomically.
//!
//! ```no_run
//! # fn main() -> Result<(), maq_eval::PlotError> {
//! let trace = maq_eval::RoutingTrace::read_json("trace.json".as_ref())?;
//! for path in maq_eval::plot_routing(&trace, None, "plots".as_ref(), 1)? {
//!     println!("{}", path.display());
//! }
//! # Ok(()) }
//! ```

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::trace::{RoutingTrace, TraceRow};

/// Width and height of a gates-over-time plot, in pixels.
pub const GATES_PLOT_SIZE: (u32, u32) = (900, 420);
/// Width of the query-usage heat map, in pixels.
pub const USAGE_PLOT_WIDTH: u32 = 900;
/// Height of the query-usage heat map for small tables; it grows so that many rows stay readable.
pub const USAGE_PLOT_MIN_HEIGHT: u32 = 420;
/// File name of the heat map that [`plot_routing`] writes.
pub const USAGE_PLOT_FILE: &str = "query_usage.png";

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("the routing trace has no rows: nothing to plot")]
    EmptyTrace,
    #[error("row 0 of the routing trace has no gates: nothing to plot")]
    NoGates,
    #[error("row {row} of the routing trace (episode {episode}, step {step}) has {got} gates, but row 0 has {expected}")]
    GateCount { row: usize, episode: usize, step: usize, expected: usize, got: usize },
    #[error("gate {query} of row {row} of the routing trace is {value}, not a finite number")]
    NonFiniteGate { row: usize, query: usize, value: f32 },
    #[error("{got} query names given for {expected} queries")]
    NameCount { expected: usize, got: usize },
    #[error("episode {episode} is not in the routing trace (its episodes: {available})")]
    UnknownEpisode { episode: usize, available: String },
    #[error("episode {episode} of task {task:?} is not in the routing trace")]
    UnknownTaskEpisode { task: String, episode: usize },
    #[error("episode {episode} has rows of several tasks ({tasks}): name the task with plot_task_gates_over_time")]
    AmbiguousEpisode { episode: usize, tasks: String },
    #[error("{}: cannot draw the plot: {message}", path.display())]
    Draw { path: PathBuf, message: String },
    /// The PNG could not be written (the error names the path).
    #[error(transparent)]
    Write(#[from] maq::Error),
}

pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;
pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Family name the bundled font is registered under; plotters' own defaults (axis labels) ask for it too.
pub(crate) const FONT: &str = "sans-serif";
static DEJAVU_SANS: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Registers the bundled font once per process; `false` only if the bundled file were not a font.
fn font_registered() -> bool {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    *REGISTERED.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, DEJAVU_SANS).is_ok())
}

/// Line colours of queries 0..16: Tableau 10 and six darker tones, all distinguishable on white and on the
/// pale stage bands. Further queries get evenly spaced hues.
const QUERY_PALETTE: [(u8, u8, u8); 16] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
    (57, 59, 121),
    (99, 121, 57),
    (140, 109, 49),
    (132, 60, 57),
    (123, 65, 115),
    (231, 186, 82),
];

/// Pale colours for stage bands (ColorBrewer Pastel1 and Set3 tones), far from every query colour.
const STAGE_PALETTE: [(u8, u8, u8); 10] = [
    (251, 180, 174),
    (179, 205, 227),
    (204, 235, 197),
    (222, 203, 228),
    (254, 217, 166),
    (255, 255, 204),
    (229, 216, 189),
    (253, 218, 236),
    (190, 186, 218),
    (217, 217, 217),
];

/// The line colour of query `i` in every routing plot, as RGB.
pub fn query_colour(i: usize) -> (u8, u8, u8) {
    match QUERY_PALETTE.get(i) {
        Some(c) => *c,
        None => {
            // Golden-angle hue steps keep neighbours apart however many queries there are.
            let hsl = HSLColor(((i - QUERY_PALETTE.len()) as f64 * 0.381_966).fract(), 0.65, 0.42);
            let c = hsl.to_rgba();
            (c.0, c.1, c.2)
        }
    }
}

/// The colour of the `i`-th stage label of a trace (in order of first appearance) in the strip above the
/// gates; its background band is the same colour, paler.
pub fn stage_colour(i: usize) -> (u8, u8, u8) {
    STAGE_PALETTE[i % STAGE_PALETTE.len()]
}

/// The heat-map colour of `t` in [0, 1] (viridis, dark purple → yellow), as RGB.
pub fn heat_colour(t: f64) -> (u8, u8, u8) {
    // Matplotlib's viridis at t = 0, 1/8, …, 1; linear in between.
    const VIRIDIS: [(f64, f64, f64); 9] = [
        (68.0, 1.0, 84.0),
        (71.0, 44.0, 122.0),
        (59.0, 81.0, 139.0),
        (44.0, 113.0, 142.0),
        (33.0, 144.0, 141.0),
        (39.0, 173.0, 129.0),
        (92.0, 200.0, 99.0),
        (170.0, 220.0, 50.0),
        (253.0, 231.0, 37.0),
    ];
    let x = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 } * 8.0;
    let i = (x.floor() as usize).min(7);
    let f = x - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round() as u8;
    (mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

pub(crate) fn rgb((r, g, b): (u8, u8, u8)) -> RGBColor {
    RGBColor(r, g, b)
}

/// Checks that the trace can be plotted and returns its number of queries.
fn check_trace(trace: &RoutingTrace) -> Result<usize, PlotError> {
    let first = trace.rows.first().ok_or(PlotError::EmptyTrace)?;
    let n = first.gates.len();
    if n == 0 {
        return Err(PlotError::NoGates);
    }
    for (row, r) in trace.rows.iter().enumerate() {
        if r.gates.len() != n {
            return Err(PlotError::GateCount { row, episode: r.episode, step: r.step, expected: n, got: r.gates.len() });
        }
        if let Some((query, value)) = r.gates.iter().enumerate().find(|(_, g)| !g.is_finite()) {
            return Err(PlotError::NonFiniteGate { row, query, value: *value });
        }
    }
    Ok(n)
}

fn query_names(names: Option<&[String]>, n: usize) -> Result<Vec<String>, PlotError> {
    match names {
        Some(names) if names.len() != n => Err(PlotError::NameCount { expected: n, got: names.len() }),
        Some(names) => Ok(names.to_vec()),
        None => Ok((0..n).map(|i| format!("q{i}")).collect()),
    }
}

/// Distinct values in order of first appearance (tasks and stages are shown in the order the trace met them).
fn distinct<'a>(values: impl Iterator<Item = &'a str>) -> Vec<String> {
    let mut seen = HashSet::new();
    values.filter(|v| seen.insert(*v)).map(str::to_string).collect()
}

fn stage_order(trace: &RoutingTrace) -> Vec<String> {
    distinct(trace.rows.iter().filter_map(|r| r.stage.as_deref()))
}

/// Draws into an in-memory RGB buffer, encodes PNG and writes it atomically.
pub(crate) fn render_png(path: &Path, (w, h): (u32, u32), draw: impl FnOnce(&Area<'_>) -> DrawResult) -> Result<(), PlotError> {
    let draw_error = |message: String| PlotError::Draw { path: path.to_path_buf(), message };
    if !font_registered() {
        return Err(draw_error("the bundled font eval/assets/DejaVuSans.ttf is not a readable font".into()));
    }
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_error(e.to_string()))?;
        draw(&root).map_err(|e| draw_error(e.to_string()))?;
        root.present().map_err(|e| draw_error(e.to_string()))?;
    }
    let image = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| draw_error("pixel buffer of the wrong size".into()))?;
    let mut png = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| draw_error(format!("cannot encode PNG: {e}")))?;
    maq::io::write_atomic(path, &png)?;
    Ok(())
}

/// Shortens `text` with an ellipsis until it is at most `max_px` wide in `font`.
pub(crate) fn fit(area: &Area<'_>, text: &str, font: &TextStyle<'_>, max_px: u32) -> Result<String, Box<dyn std::error::Error>> {
    if area.estimate_text_size(text, font)?.0 <= max_px {
        return Ok(text.to_string());
    }
    // At least one character before the ellipsis, or nothing: a lone "…" tells the reader nothing.
    let mut chars: Vec<char> = text.chars().collect();
    while chars.len() > 1 {
        chars.pop();
        let candidate: String = chars.iter().collect::<String>() + "…";
        if area.estimate_text_size(&candidate, font)?.0 <= max_px {
            return Ok(candidate);
        }
    }
    Ok(String::new())
}

/// Plots the gates of `episode` over its steps, one line per query (Figure 4 of the paper). The episode
/// must belong to one task; when episodes are numbered per task, use [`plot_task_gates_over_time`].
pub fn plot_gates_over_time(trace: &RoutingTrace, episode: usize, names: Option<&[String]>, path: &Path) -> Result<(), PlotError> {
    let n = check_trace(trace)?;
    let rows: Vec<&TraceRow> = trace.rows.iter().filter(|r| r.episode == episode).collect();
    if rows.is_empty() {
        let mut episodes: Vec<usize> = trace.rows.iter().map(|r| r.episode).collect();
        episodes.sort_unstable();
        episodes.dedup();
        let mut available: Vec<String> = episodes.iter().take(20).map(usize::to_string).collect();
        if episodes.len() > 20 {
            available.push(format!("… ({} in all)", episodes.len()));
        }
        return Err(PlotError::UnknownEpisode { episode, available: available.join(", ") });
    }
    let tasks = distinct(rows.iter().map(|r| r.task.as_str()));
    if tasks.len() > 1 {
        return Err(PlotError::AmbiguousEpisode { episode, tasks: tasks.join(", ") });
    }
    draw_episode(rows, &query_names(names, n)?, &stage_order(trace), path)
}

/// Plots the gates of `episode` of `task` over its steps, one line per query.
pub fn plot_task_gates_over_time(
    trace: &RoutingTrace,
    task: &str,
    episode: usize,
    names: Option<&[String]>,
    path: &Path,
) -> Result<(), PlotError> {
    let n = check_trace(trace)?;
    let rows: Vec<&TraceRow> = trace.rows.iter().filter(|r| r.episode == episode && r.task == task).collect();
    if rows.is_empty() {
        return Err(PlotError::UnknownTaskEpisode { task: task.to_string(), episode });
    }
    draw_episode(rows, &query_names(names, n)?, &stage_order(trace), path)
}

/// A run of consecutive steps with one stage label, `[start, end)` in steps.
struct StageSpan<'a> {
    stage: &'a str,
    start: f64,
    end: f64,
}

/// Stage spans of an episode's rows (sorted by step): a row's stage lasts until the next row's step, the last
/// row's for one more gap (chunks are often predicted every few steps, not every step).
fn stage_spans<'a>(rows: &[&'a TraceRow], end: f64) -> Vec<StageSpan<'a>> {
    let mut spans: Vec<StageSpan<'a>> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        let next = rows.get(i + 1).map_or(end, |n| n.step as f64);
        let Some(stage) = r.stage.as_deref() else { continue };
        match spans.last_mut() {
            Some(last) if last.stage == stage && last.end == r.step as f64 => last.end = next,
            _ => spans.push(StageSpan { stage, start: r.step as f64, end: next }),
        }
    }
    spans
}

fn draw_episode(mut rows: Vec<&TraceRow>, names: &[String], stages: &[String], path: &Path) -> Result<(), PlotError> {
    rows.sort_by_key(|r| r.step);
    let (first, last) = (rows[0], rows[rows.len() - 1]);
    let gap = if rows.len() > 1 { last.step - rows[rows.len() - 2].step } else { 1 }.max(1);
    let (x0, x1) = (first.step as f64, (last.step + gap) as f64);
    let spans = stage_spans(&rows, x1);
    // With stages, a labelled strip sits above the gates, between y = 1.04 and 1.14.
    let (y0, y1) = (-0.02, if spans.is_empty() { 1.04 } else { 1.16 });
    let n = names.len();
    render_png(path, GATES_PLOT_SIZE, |root| {
        let (plot, legend) = root.split_horizontally(GATES_PLOT_SIZE.0 - 170);
        // A long task name is shortened, never the episode number.
        let title_font = TextStyle::from((FONT, 18).into_font());
        let (prefix, suffix) = ("Router gates over time: ", format!(", episode {}", first.episode));
        let room = plot.dim_in_pixel().0 as i64 - 20 - plot.estimate_text_size(&format!("{prefix}{suffix}"), &title_font)?.0 as i64;
        let title = format!("{prefix}{}{suffix}", fit(&plot, &first.task, &title_font, room.max(0) as u32)?);
        let mut chart = ChartBuilder::on(&plot)
            .caption(title, (FONT, 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        let y_label = |v: &f64| if *v > 1.0001 || *v < -0.0001 { String::new() } else { format!("{v:.1}") };
        // Steps are whole numbers: short episodes get no "5, 5, 6" from rounded fractional ticks.
        let x_label = |v: &f64| if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { String::new() };
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("gate weight")
            .y_labels(8)
            .x_labels(10)
            .y_label_formatter(&y_label)
            .x_label_formatter(&x_label)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .bold_line_style(RGBColor(220, 220, 220))
            .light_line_style(TRANSPARENT)
            .draw()?;

        let stage_colour = |s: &str| rgb(stage_colour(stages.iter().position(|x| x == s).unwrap_or(0)));
        chart
            .draw_series(spans.iter().map(|s| Rectangle::new([(s.start, y0), (s.end, 1.02)], stage_colour(s.stage).mix(0.45).filled())))?;
        chart.draw_series(spans.iter().map(|s| Rectangle::new([(s.start, 1.04), (s.end, 1.14)], stage_colour(s.stage).filled())))?;
        let stage_font = TextStyle::from((FONT, 12).into_font()).color(&BLACK).pos(Pos::new(HPos::Center, VPos::Center));
        for s in &spans {
            let width = chart.backend_coord(&(s.end, 1.0)).0 - chart.backend_coord(&(s.start, 1.0)).0;
            let label = fit(&plot, s.stage, &stage_font, width.saturating_sub(4).max(0) as u32)?;
            if !label.is_empty() {
                chart.draw_series(std::iter::once(Text::new(label, ((s.start + s.end) / 2.0, 1.09), stage_font.clone())))?;
            }
        }

        for q in 0..n {
            let colour = rgb(query_colour(q));
            let points: Vec<(f64, f64)> = rows.iter().map(|r| (r.step as f64, r.gates[q] as f64)).collect();
            chart.draw_series(LineSeries::new(points.iter().copied(), colour.stroke_width(2)))?;
            // Open-loop policies predict one chunk every few steps: markers show where the chunks are.
            if rows.len() <= 60 {
                chart.draw_series(points.iter().map(|p| Circle::new(*p, 3, colour.filled())))?;
            }
        }

        // The legend has its own panel so that it never hides a line.
        let legend_font = TextStyle::from((FONT, 13).into_font()).color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
        legend.draw(&Text::new("queries", (10, 44), TextStyle::from((FONT, 14).into_font()).color(&BLACK)))?;
        // One column of up to 16 entries, two or three narrower ones for more; past 48, a count of the rest.
        let per_column = 16;
        let columns = n.div_ceil(per_column).min(3);
        let column_w = 160 / columns as i32;
        let shown = n.min(per_column * columns);
        for (q, name) in names.iter().enumerate().take(shown) {
            let (x, y) = (8 + (q / per_column) as i32 * column_w, 74 + (q % per_column) as i32 * 20);
            legend.draw(&PathElement::new(vec![(x, y), (x + 16, y)], rgb(query_colour(q)).stroke_width(3)))?;
            legend.draw(&Text::new(fit(&legend, name, &legend_font, (column_w - 24) as u32)?, (x + 20, y), legend_font.clone()))?;
        }
        if shown < n {
            legend.draw(&Text::new(format!("… and {} more", n - shown), (8, 74 + per_column as i32 * 20), legend_font.clone()))?;
        }
        Ok(())
    })
}

/// Mean gate per query over one group of rows (a task or a stage).
#[derive(Debug, Clone, PartialEq)]
pub struct UsageRow {
    pub label: String,
    /// Number of trace rows (chunks) averaged.
    pub chunks: usize,
    /// Mean gate of each query.
    pub mean_gates: Vec<f64>,
}

/// The table behind the heat map: mean gates per task and, over all tasks, per stage label.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryUsage {
    pub queries: usize,
    pub by_task: Vec<UsageRow>,
    /// Empty when no row carries a stage label.
    pub by_stage: Vec<UsageRow>,
}

/// Mean gates per task and per stage, in the order the trace first meets them.
pub fn query_usage(trace: &RoutingTrace) -> Result<QueryUsage, PlotError> {
    let n = check_trace(trace)?;
    let mean = |label: &String, keep: &dyn Fn(&TraceRow) -> bool| {
        let mut sum = vec![0.0f64; n];
        let mut chunks = 0;
        for r in trace.rows.iter().filter(|r| keep(r)) {
            chunks += 1;
            sum.iter_mut().zip(&r.gates).for_each(|(s, g)| *s += *g as f64);
        }
        UsageRow { label: label.clone(), chunks, mean_gates: sum.into_iter().map(|s| s / chunks as f64).collect() }
    };
    let tasks = distinct(trace.rows.iter().map(|r| r.task.as_str()));
    let by_task = tasks.iter().map(|t| mean(t, &|r: &TraceRow| &r.task == t)).collect();
    let by_stage = stage_order(trace).iter().map(|s| mean(s, &|r: &TraceRow| r.stage.as_ref() == Some(s))).collect();
    Ok(QueryUsage { queries: n, by_task, by_stage })
}

/// Pixel geometry of the heat map: one or two panels (tasks, stages) of equal columns, a colour bar on the right.
struct HeatmapLayout {
    height: u32,
    left: i32,
    /// Width of all columns together; columns split it evenly (to the pixel), whatever their number.
    span: i32,
    queries: i32,
    /// Width of one column, rounded down (0 for more queries than pixels).
    col_w: i32,
    cell_h: i32,
    /// Per panel: y of its title and y of its first row of cells.
    panels: Vec<(i32, i32)>,
    bar_x: i32,
    bar_top: i32,
    bar_bottom: i32,
}

const HEAT_TITLE_H: i32 = 48;
const HEAT_PANEL_HEAD: i32 = 46;
const HEAT_GAP: i32 = 14;
const HEAT_BOTTOM: i32 = 18;

impl HeatmapLayout {
    fn new(queries: usize, panel_rows: &[usize]) -> Self {
        let total_rows: i32 = panel_rows.iter().map(|r| *r as i32).sum();
        let panels_n = panel_rows.len() as i32;
        let overhead = HEAT_TITLE_H + panels_n * HEAT_PANEL_HEAD + (panels_n - 1) * HEAT_GAP + HEAT_BOTTOM;
        let cell_h = ((USAGE_PLOT_MIN_HEIGHT as i32 - overhead) / total_rows.max(1)).clamp(22, 48);
        let height = (USAGE_PLOT_MIN_HEIGHT as i32).max(overhead + total_rows * cell_h) as u32;
        let left = 190;
        let span = USAGE_PLOT_WIDTH as i32 - 130 - left;
        let col_w = span / queries as i32;
        let mut panels = Vec::new();
        let mut y = HEAT_TITLE_H;
        for rows in panel_rows {
            panels.push((y, y + HEAT_PANEL_HEAD));
            y += HEAT_PANEL_HEAD + *rows as i32 * cell_h + HEAT_GAP;
        }
        let bar_top = panels[0].1;
        let bar_bottom = y - HEAT_GAP;
        Self {
            height,
            left,
            span,
            queries: queries as i32,
            col_w,
            cell_h,
            panels,
            bar_x: USAGE_PLOT_WIDTH as i32 - 100,
            bar_top,
            bar_bottom,
        }
    }

    /// `(x0, y0, x1, y1)` of a cell, borders included.
    fn cell(&self, panel: usize, row: usize, col: usize) -> (i32, i32, i32, i32) {
        let x = |c: i32| self.left + (c as i64 * self.span as i64 / self.queries as i64) as i32;
        let y0 = self.panels[panel].1 + row as i32 * self.cell_h;
        (x(col as i32), y0, x(col as i32 + 1), y0 + self.cell_h)
    }
}

/// Heat map of the mean gate per task × query and, when rows carry stage labels, per stage × query; each
/// cell prints its value; one colour scale (0 to the largest mean) for both panels, shown as a colour bar.
pub fn plot_query_usage(trace: &RoutingTrace, names: Option<&[String]>, path: &Path) -> Result<(), PlotError> {
    let usage = query_usage(trace)?;
    let names = query_names(names, usage.queries)?;
    let mut panels: Vec<(&str, &[UsageRow])> = vec![("mean gate per task", &usage.by_task)];
    if !usage.by_stage.is_empty() {
        panels.push(("mean gate per stage (all tasks)", &usage.by_stage));
    }
    let layout = HeatmapLayout::new(usage.queries, &panels.iter().map(|p| p.1.len()).collect::<Vec<_>>());
    let vmax = panels.iter().flat_map(|p| p.1.iter()).flat_map(|r| r.mean_gates.iter().copied()).fold(0.0, f64::max);
    // A trace of all-zero gates still gets a readable scale.
    let vmax = if vmax > 0.0 { vmax } else { 1.0 };
    let episodes: HashSet<(&str, usize)> = trace.rows.iter().map(|r| (r.task.as_str(), r.episode)).collect();
    let title =
        format!("Query usage: mean router gate ({} queries, {} episodes, {} chunks)", usage.queries, episodes.len(), trace.rows.len());
    render_png(path, (USAGE_PLOT_WIDTH, layout.height), |root| {
        let black = |size: u32, h: HPos, v: VPos| TextStyle::from((FONT, size).into_font()).color(&BLACK).pos(Pos::new(h, v));
        root.draw(&Text::new(title, (USAGE_PLOT_WIDTH as i32 / 2, 16), black(18, HPos::Center, VPos::Top)))?;
        let value_size = if layout.col_w >= 40 { 13 } else { 11 };
        for (p, (panel_title, rows)) in panels.iter().enumerate() {
            let (title_y, _) = layout.panels[p];
            root.draw(&Text::new(*panel_title, (12, title_y + 10), black(14, HPos::Left, VPos::Center)))?;
            let head = black(12, HPos::Center, VPos::Center);
            // Columns too narrow for a shortened name (many queries) are labelled every few columns by index.
            let every = if layout.col_w >= 30 {
                1
            } else {
                let index_w = root.estimate_text_size(&format!("{}", names.len() - 1), &head)?.0 as i32;
                ((index_w + 8) as f64 * layout.queries as f64 / layout.span as f64).ceil() as usize
            };
            for (q, name) in names.iter().enumerate().step_by(every) {
                let (x0, y0, x1, _) = layout.cell(p, 0, q);
                let label = if every == 1 { fit(root, name, &head, (layout.col_w - 4).max(0) as u32)? } else { q.to_string() };
                root.draw(&Text::new(label, ((x0 + x1) / 2, y0 - 12), head.clone()))?;
            }
            let row_font = black(13, HPos::Right, VPos::Center);
            for (i, row) in rows.iter().enumerate() {
                let (x0, y0, _, y1) = layout.cell(p, i, 0);
                let label = fit(root, &row.label, &row_font, (layout.left - 20) as u32)?;
                root.draw(&Text::new(label, (x0 - 8, (y0 + y1) / 2), row_font.clone()))?;
                for (q, v) in row.mean_gates.iter().enumerate() {
                    let t = v / vmax;
                    let (x0, y0, x1, y1) = layout.cell(p, i, q);
                    // A white 1 px border separates cells wide enough to spare it.
                    let inset = if x1 - x0 >= 4 { 1 } else { 0 };
                    root.draw(&Rectangle::new([(x0 + inset, y0 + 1), (x1 - inset, y1 - 1)], rgb(heat_colour(t)).filled()))?;
                    // Values need about 30 px; narrower cells (many queries) show colour only.
                    if layout.col_w >= 30 {
                        let ink = if t > 0.6 { BLACK } else { WHITE };
                        let style = TextStyle::from((FONT, value_size).into_font()).color(&ink).pos(Pos::new(HPos::Center, VPos::Center));
                        root.draw(&Text::new(format!("{v:.2}"), ((x0 + x1) / 2, (y0 + y1) / 2), style))?;
                    }
                }
            }
        }
        // Colour bar: top is the largest mean, bottom zero.
        let (bx, top, bottom) = (layout.bar_x, layout.bar_top, layout.bar_bottom);
        for y in top..bottom {
            let t = (bottom - 1 - y) as f64 / (bottom - 1 - top).max(1) as f64;
            root.draw(&PathElement::new(vec![(bx, y), (bx + 18, y)], rgb(heat_colour(t))))?;
        }
        root.draw(&Rectangle::new([(bx, top), (bx + 18, bottom)], BLACK.stroke_width(1)))?;
        root.draw(&Text::new("mean gate", (bx + 9, top - 12), black(12, HPos::Center, VPos::Center)))?;
        let tick = black(12, HPos::Left, VPos::Center);
        for (frac, value) in [(0.0, 0.0), (0.5, vmax / 2.0), (1.0, vmax)] {
            let y = bottom - 1 - (frac * (bottom - 1 - top) as f64).round() as i32;
            root.draw(&PathElement::new(vec![(bx + 18, y), (bx + 23, y)], BLACK))?;
            root.draw(&Text::new(format!("{value:.2}"), (bx + 27, y), tick.clone()))?;
        }
        Ok(())
    })
}

/// A file-name-safe form of a task name.
fn slug(task: &str) -> String {
    // ASCII and at most 40 characters, so that file names stay portable and short.
    let s: String =
        task.chars().take(40).map(|c| if c.is_ascii_alphanumeric() || c == '-' { c.to_ascii_lowercase() } else { '_' }).collect();
    if s.is_empty() {
        "task".into()
    } else {
        s
    }
}

/// Writes the query-usage heat map (`query_usage.png`) and the gates over time of the first
/// `episodes_per_task` episodes of each task (`gates_<task>_ep<episode>.png`) into `out_dir`; returns the
/// paths written, the heat map first. `episodes_per_task = 0` writes the heat map only. Creates `out_dir`.
pub fn plot_routing(
    trace: &RoutingTrace,
    names: Option<&[String]>,
    out_dir: &Path,
    episodes_per_task: usize,
) -> Result<Vec<PathBuf>, PlotError> {
    let n = check_trace(trace)?;
    query_names(names, n)?;
    std::fs::create_dir_all(out_dir).map_err(|e| maq::Error::io(out_dir, e))?;
    let usage_path = out_dir.join(USAGE_PLOT_FILE);
    plot_query_usage(trace, names, &usage_path)?;
    let mut paths = vec![usage_path];
    let mut file_names = HashSet::new();
    for task in distinct(trace.rows.iter().map(|r| r.task.as_str())) {
        let mut episodes: Vec<usize> = Vec::new();
        for r in trace.rows.iter().filter(|r| r.task == task) {
            if !episodes.contains(&r.episode) {
                episodes.push(r.episode);
            }
        }
        for episode in episodes.into_iter().take(episodes_per_task) {
            let mut file = format!("gates_{}_ep{episode}.png", slug(&task));
            // Two task names can share a slug ("pick place", "pick_place"): never overwrite a plot.
            let mut k = 2;
            while !file_names.insert(file.clone()) {
                file = format!("gates_{}_{k}_ep{episode}.png", slug(&task));
                k += 1;
            }
            let path = out_dir.join(file);
            plot_task_gates_over_time(trace, &task, episode, names, &path)?;
            paths.push(path);
        }
    }
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(task: &str, episode: usize, step: usize, stage: Option<&str>, gates: Vec<f32>) -> TraceRow {
        TraceRow { episode, step, task: task.into(), stage: stage.map(str::to_string), gates }
    }

    #[test]
    fn stage_spans_merge_runs_and_extend_to_the_next_chunk() {
        let rows = [
            row("t", 0, 0, Some("reach"), vec![1.0]),
            row("t", 0, 5, Some("reach"), vec![1.0]),
            row("t", 0, 10, None, vec![1.0]),
            row("t", 0, 15, Some("grasp"), vec![1.0]),
        ];
        let refs: Vec<&TraceRow> = rows.iter().collect();
        let spans: Vec<(&str, f64, f64)> = stage_spans(&refs, 20.0).iter().map(|s| (s.stage, s.start, s.end)).collect();
        assert_eq!(spans, vec![("reach", 0.0, 10.0), ("grasp", 15.0, 20.0)]);
    }

    #[test]
    fn heat_colour_runs_from_viridis_purple_to_yellow() {
        assert_eq!(heat_colour(0.0), (68, 1, 84));
        assert_eq!(heat_colour(1.0), (253, 231, 37));
        assert_eq!(heat_colour(0.5), (33, 144, 141));
        assert_eq!(heat_colour(7.0), heat_colour(1.0));
        assert_eq!(heat_colour(f64::NAN), heat_colour(0.0));
    }

    #[test]
    fn query_colours_are_distinct_for_many_queries() {
        let colours: HashSet<_> = (0..40).map(query_colour).collect();
        assert_eq!(colours.len(), 40);
    }

    /// Every cell of the heat map is filled with the colour of its value: the dominant one is the hottest.
    #[test]
    fn heat_map_cells_carry_their_values_colour() {
        let mut trace = RoutingTrace::default();
        for step in 0..10 {
            let (stage, gates) = if step < 5 { ("grasp", vec![0.1, 0.7, 0.1, 0.1]) } else { ("insert", vec![0.2, 0.5, 0.2, 0.1]) };
            trace.push(row("insertion", 0, step, Some(stage), gates));
            trace.push(row("transfer", 1, step, Some("grasp"), vec![0.4, 0.2, 0.2, 0.2]));
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("usage.png");
        plot_query_usage(&trace, None, &path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let usage = query_usage(&trace).unwrap();
        let layout = HeatmapLayout::new(4, &[usage.by_task.len(), usage.by_stage.len()]);
        assert_eq!(img.dimensions(), (USAGE_PLOT_WIDTH, layout.height));
        let vmax = usage.by_task[0].mean_gates[1];
        assert!((vmax - 0.6).abs() < 1e-6);
        let mut hottest = (0, 0, 0, -1.0f64);
        for (p, rows) in [&usage.by_task, &usage.by_stage].into_iter().enumerate() {
            for (i, r) in rows.iter().enumerate() {
                for (q, v) in r.mean_gates.iter().enumerate() {
                    // A corner of the cell, clear of the printed value.
                    let (x0, y0, ..) = layout.cell(p, i, q);
                    let px = img.get_pixel(x0 as u32 + 3, y0 as u32 + 3).0;
                    assert_eq!((px[0], px[1], px[2]), heat_colour(v / vmax), "panel {p} row {i} query {q}");
                    let heat = px[0] as f64 + px[1] as f64; // viridis gets redder and greener as it heats up
                    if heat > hottest.3 {
                        hottest = (p, i, q, heat);
                    }
                }
            }
        }
        assert_eq!((hottest.0, hottest.1, hottest.2), (0, 0, 1), "insertion's query 1 is the hottest cell");
    }
}
