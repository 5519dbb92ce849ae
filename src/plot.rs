//! The replay plot (`trackfuse replay --plot`): the first thing a user looks
//! at. Top view of the fused track coloured by mode; the claimed horizontal
//! sigma over time; and, with a truth file, the horizontal error over time
//! against that sigma. SVG only, through plotters' SVG backend.

use plotters::prelude::*;
use std::path::Path;
use trackfuse_core::fused::Mode;

/// One plotted sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotPoint {
    pub t_s: f64,
    pub mode: Mode,
    pub x: f64,
    pub y: f64,
    pub sigma_h: f64,
    /// Horizontal error against truth, m, when a truth file was given.
    pub error_h: Option<f64>,
    /// With `--smooth`, on a smoothed row: the forward filter's error
    /// against truth before smoothing, m.
    pub forward_error_h: Option<f64>,
}

/// Keeps every `stride`-th sample and every mode change, so the SVG stays
/// small for long recordings without hiding a transition.
#[derive(Debug, Clone)]
pub struct PlotDecimator {
    stride: usize,
    count: usize,
    last_mode: Option<Mode>,
    pub points: Vec<PlotPoint>,
}

impl PlotDecimator {
    /// A decimator that keeps about `target` points out of `expected`.
    pub fn new(expected: usize, target: usize) -> Self {
        Self {
            stride: (expected / target.max(1)).max(1),
            count: 0,
            last_mode: None,
            points: Vec::with_capacity(target + 64),
        }
    }

    pub fn push(&mut self, p: PlotPoint) {
        let changed = self.last_mode != Some(p.mode);
        if changed || self.count.is_multiple_of(self.stride) {
            self.points.push(p);
        }
        self.last_mode = Some(p.mode);
        self.count += 1;
    }
}

/// An axis label for a length in metres: "10 um", "2.5 mm", "1 m".
fn length_label(v: f64) -> String {
    let (x, unit) = if v >= 1.0 {
        (v, "m")
    } else if v >= 1e-3 {
        (v * 1e3, "mm")
    } else if v >= 1e-6 {
        (v * 1e6, "um")
    } else {
        (v * 1e9, "nm")
    };
    let s = format!("{x:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    format!("{s} {unit}")
}

fn mode_colour(m: Mode) -> RGBColor {
    match m {
        Mode::Tracker => RGBColor(0x1b, 0x9e, 0x77),
        Mode::DeadReckoning => RGBColor(0xd9, 0x5f, 0x02),
        Mode::Invalid => RGBColor(0x99, 0x99, 0x99),
    }
}

/// Writes the plot. Errors are plotting or file errors, as text.
pub fn write_replay_plot(path: &Path, title: &str, points: &[PlotPoint]) -> Result<(), String> {
    let root = SVGBackend::new(path, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| e.to_string())?;
    let (top, bottom) = root.split_vertically(560);
    draw_top_view(&top, points).map_err(|e| e.to_string())?;
    draw_time_series(&bottom, points).map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

type Area<'a> = DrawingArea<SVGBackend<'a>, plotters::coord::Shift>;

fn draw_top_view<'a>(
    area: &Area<'a>,
    points: &[PlotPoint],
) -> Result<(), Box<dyn std::error::Error + 'a>> {
    let valid: Vec<&PlotPoint> = points.iter().filter(|p| p.mode != Mode::Invalid).collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in &valid {
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.y);
        y1 = y1.max(p.y);
    }
    if valid.is_empty() {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    // Equal scales on both axes: a top view must not distort the track.
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let half = ((x1 - x0).max((y1 - y0) * 2.0) / 2.0).max(0.5) * 1.05;
    let (xr, yr) = (cx - half..cx + half, cy - half / 2.0..cy + half / 2.0);
    let mut chart = ChartBuilder::on(area)
        .caption("top view of the fused track (n frame)", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, yr)?;
    chart
        .configure_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .draw()?;
    for mode in [Mode::Tracker, Mode::DeadReckoning] {
        // One polyline per run of this mode.
        let runs = runs_of(points, |p| (p.mode == mode).then_some((p.x, p.y)));
        let colour = mode_colour(mode);
        for (i, run) in runs.into_iter().enumerate() {
            let series = chart.draw_series(LineSeries::new(run, colour.stroke_width(2)))?;
            if i == 0 {
                series.label(mode.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3))
                });
            }
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// The dead-reckoning spans, s since `t0` (an open one ends at `t1`).
fn dead_reckoning_spans(points: &[PlotPoint], t0: f64, t1: f64) -> Vec<(f64, f64)> {
    let mut start = None;
    let mut spans = Vec::new();
    for p in points {
        match (p.mode == Mode::DeadReckoning, start) {
            (true, None) => start = Some(p.t_s - t0),
            (false, Some(s)) => {
                spans.push((s, p.t_s - t0));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        spans.push((s, t1 - t0));
    }
    spans
}

/// The points `f` gives, one polyline per run of consecutive points it
/// gives one for.
fn runs_of(
    points: &[PlotPoint],
    f: impl Fn(&PlotPoint) -> Option<(f64, f64)>,
) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for p in points {
        match f(p) {
            Some(xy) => {
                if !open {
                    runs.push(Vec::new());
                    open = true;
                }
                if let Some(r) = runs.last_mut() {
                    r.push(xy);
                }
            }
            None => open = false,
        }
    }
    runs
}

fn draw_time_series<'a>(
    area: &Area<'a>,
    points: &[PlotPoint],
) -> Result<(), Box<dyn std::error::Error + 'a>> {
    let t0 = points.first().map_or(0.0, |p| p.t_s);
    let t1 = points.last().map_or(1.0, |p| p.t_s).max(t0 + 1e-3);
    let finite = |v: f64| v.is_finite() && v > 0.0;
    let mut lo = f64::MAX;
    let mut hi = f64::MIN;
    for p in points {
        for v in [Some(p.sigma_h), p.error_h, p.forward_error_h]
            .into_iter()
            .flatten()
        {
            if finite(v) {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if lo > hi {
        (lo, hi) = (1e-6, 1.0);
    }
    let (lo, hi) = ((lo / 2.0).max(1e-9), hi * 2.0);
    let has_truth = points.iter().any(|p| p.error_h.is_some());
    let smoothed = points.iter().any(|p| p.forward_error_h.is_some());
    let caption = match (has_truth, smoothed) {
        (true, true) => "horizontal sigma claimed, error against truth forward and smoothed",
        (true, false) => "horizontal sigma claimed and error against truth",
        _ => "horizontal sigma claimed",
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..(t1 - t0), (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("time since start [s]")
        .y_desc("horizontal, log scale")
        .y_label_formatter(&|v| length_label(*v))
        .draw()?;
    // Occlusions shaded: spans where the mode is dead reckoning.
    let spans = dead_reckoning_spans(points, t0, t1);
    let shade = mode_colour(Mode::DeadReckoning).mix(0.12);
    chart.draw_series(
        spans
            .iter()
            .map(|&(a, b)| Rectangle::new([(a, lo), (b, hi)], shade.filled())),
    )?;
    if smoothed {
        // The forward filter's error where smoothing changed the row, one
        // polyline per smoothed occlusion.
        let grey = RGBColor(0x55, 0x55, 0x55);
        let runs = runs_of(points, |p| {
            p.forward_error_h
                .filter(|&e| finite(e))
                .map(|e| (p.t_s - t0, e))
        });
        for (i, run) in runs.into_iter().enumerate() {
            let series = chart.draw_series(LineSeries::new(run, grey.stroke_width(2)))?;
            if i == 0 {
                series
                    .label("|error| forward, before smoothing")
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], grey.stroke_width(3))
                    });
            }
        }
    }
    if has_truth {
        let err: Vec<(f64, f64)> = points
            .iter()
            .filter_map(|p| p.error_h.filter(|&e| finite(e)).map(|e| (p.t_s - t0, e)))
            .collect();
        chart
            .draw_series(LineSeries::new(err, RED.mix(0.6).stroke_width(1)))?
            .label(if smoothed {
                "|error| against truth (smoothed)"
            } else {
                "|error| against truth"
            })
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    }
    let sigma: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| finite(p.sigma_h))
        .map(|p| (p.t_s - t0, p.sigma_h))
        .collect();
    chart
        .draw_series(LineSeries::new(sigma, BLUE.stroke_width(2)))?
        .label("sigma_m claimed (1 sigma)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(3)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn length_labels() {
        assert_eq!(length_label(1e-5), "10 um");
        assert_eq!(length_label(0.0025), "2.5 mm");
        assert_eq!(length_label(1.0), "1 m");
        assert_eq!(length_label(3e-7), "300 nm");
    }

    #[test]
    fn decimator_keeps_every_mode_change() {
        let mut d = PlotDecimator::new(1000, 10);
        for i in 0..1000 {
            let mode = if (500..503).contains(&i) {
                Mode::DeadReckoning
            } else {
                Mode::Tracker
            };
            d.push(PlotPoint {
                t_s: i as f64,
                mode,
                x: 0.0,
                y: 0.0,
                sigma_h: 1.0,
                error_h: None,
                forward_error_h: None,
            });
        }
        assert!(d.points.iter().any(|p| p.t_s == 500.0) && d.points.iter().any(|p| p.t_s == 503.0));
        assert!(d.points.len() < 20);
    }

    #[test]
    fn writes_an_svg() {
        let dir = std::env::temp_dir().join(format!("trackfuse-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.svg");
        let pts: Vec<PlotPoint> = (0..100)
            .map(|i| PlotPoint {
                t_s: i as f64 * 0.1,
                mode: if i > 50 {
                    Mode::DeadReckoning
                } else {
                    Mode::Tracker
                },
                x: (i as f64 * 0.1).cos(),
                y: (i as f64 * 0.1).sin(),
                sigma_h: 1e-4 * (1.0 + i as f64),
                error_h: Some(5e-5),
                forward_error_h: (i > 50).then_some(1e-3),
            })
            .collect();
        write_replay_plot(&path, "test", &pts).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("dead_reckoning") && svg.contains("sigma_m")
        );
        assert!(svg.contains("before smoothing") && svg.contains("(smoothed)"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
