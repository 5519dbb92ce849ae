//! `calibrate --method drive --report REPORT.svg`: one SVG page in the
//! style of the turntable methods' report (`calibrate_report.rs`).
//!
//! 1. The drive seen from above: the tracker's fixes in n, x against y.
//! 2. The residuals over the drive: each fix against the model with its
//!    window's own start position and velocity, x, y and z in n, mm.
//! 3. What each manoeuvre contributed: every window's share of what is known
//!    of yaw, pitch and roll over the drive, and the shares summed per kind
//!    of manoeuvre (left and right turns, speeding up, slowing down, steady).

use super::calibrate_report::{draw_legend, err, range};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use trackfuse_core::calibration::drive::DriveSolution;
use trackfuse_core::samples::TrackerReport;

const WIDTH: u32 = 1500;
const HEIGHT: u32 = 1400;
const FONT: &str = "sans-serif";
/// At most this many points per series: the page stays a few MB.
const MAX_POINTS: usize = 4000;

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// Every `n`th item, so that at most [`MAX_POINTS`] remain.
fn decimated<T: Copy>(items: &[T]) -> impl Iterator<Item = T> + '_ {
    let step = items.len().div_ceil(MAX_POINTS).max(1);
    items.iter().step_by(step).copied()
}

/// The SVG report of a drive's solution.
pub fn render(
    tracker: &[TrackerReport],
    sol: &DriveSolution,
    ahrs: &Path,
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let parts = root.split_by_breakpoints([] as [i32; 0], [70i32, 560, 1000]);
        let title = format!(
            "trackfuse calibrate --method drive: {} ({} fixes in {} windows)",
            ahrs.display(),
            sol.fixes_used,
            sol.windows.len()
        );
        let d = sol.angles.to_deg();
        let sg = sol.angle_sigma.map(f64::to_degrees);
        let sub = format!(
            "C_g^n yaw {:.4} +- {:.4}, pitch {:.4} +- {:.4}, roll {:.4} +- {:.4} deg (1 sigma); lever arm x {:.1} y {:.1} mm; time offset {:+.2} ms",
            d[0],
            sg[0],
            d[1],
            sg[1],
            d[2],
            sg[2],
            sol.lever_arm_b.x * 1e3,
            sol.lever_arm_b.y * 1e3,
            sol.time_offset_s * 1e3
        );
        parts[0]
            .draw(&Text::new(title, (15, 12), (FONT, 22).into_font()))
            .map_err(err)?;
        parts[0]
            .draw(&Text::new(sub, (15, 44), (FONT, 15).into_font()))
            .map_err(err)?;
        let top = parts[1].split_evenly((1, 2));
        draw_track(&top[0], tracker)?;
        draw_kind_shares(&top[1], sol)?;
        draw_residuals(&parts[2], sol)?;
        draw_window_shares(&parts[3], sol)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

fn draw_track(area: &Area<'_>, tracker: &[TrackerReport]) -> Result<(), String> {
    let fixes: Vec<(f64, f64)> = tracker
        .iter()
        .filter_map(|r| r.position.map(|p| (p.x, p.y)))
        .collect();
    let points: Vec<(f64, f64)> = decimated(&fixes).collect();
    let xr = range(points.iter().map(|p| p.0), false);
    let yr = range(points.iter().map(|p| p.1), false);
    let mut chart = ChartBuilder::on(area)
        .caption("the drive: tracker fixes in n (top view)", (FONT, 14))
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(55)
        .build_cartesian_2d(xr, yr)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x, m")
        .y_desc("y, m")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(LineSeries::new(points, &BLUE))
        .map_err(err)?;
    Ok(())
}

fn draw_residuals(area: &Area<'_>, sol: &DriveSolution) -> Result<(), String> {
    let points: Vec<_> = decimated(&sol.residuals).collect();
    let series = |i: usize| -> Vec<(f64, f64)> {
        points
            .iter()
            .map(|r| (r.t_s, r.residual[i] * 1e3))
            .collect()
    };
    let all: Vec<Vec<(f64, f64)>> = (0..3).map(series).collect();
    let xr = range(points.iter().map(|r| r.t_s), false);
    let yr = range(all.iter().flatten().map(|p| p.1), true);
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "residuals over the drive (each window's start position and velocity removed); RMS x {:.3} y {:.3} z {:.3} mm",
                sol.rms.x * 1e3,
                sol.rms.y * 1e3,
                sol.rms.z * 1e3
            ),
            (FONT, 14),
        )
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, yr)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time, s from the first AHRS sample")
        .y_desc("residual in n, mm")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    for (series, (name, color)) in all.into_iter().zip([("x", BLUE), ("y", GREEN), ("z", RED)]) {
        chart
            .draw_series(
                series
                    .into_iter()
                    .map(|p| Circle::new(p, 1, color.filled())),
            )
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| Circle::new((x + 8, y), 3, color.filled()));
    }
    draw_legend(&mut chart)?;
    Ok(())
}

const ANGLE_COLOURS: [(&str, RGBColor); 3] = [("yaw", BLUE), ("pitch", GREEN), ("roll", RED)];

fn draw_window_shares(area: &Area<'_>, sol: &DriveSolution) -> Result<(), String> {
    let xr = range(sol.windows.iter().map(|w| w.start_s), false);
    let top = sol.windows.iter().flat_map(|w| w.share).fold(0.0, f64::max) * 100.0;
    let mut chart = ChartBuilder::on(area)
        .caption(
            "what each window contributed: its share of what is known of each angle",
            (FONT, 14),
        )
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, 0.0..(top * 1.1).max(1e-3))
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("window start, s")
        .y_desc("share, %")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    for (i, (name, color)) in ANGLE_COLOURS.into_iter().enumerate() {
        let line: Vec<(f64, f64)> = sol
            .windows
            .iter()
            .map(|w| (w.start_s, w.share[i] * 100.0))
            .collect();
        chart
            .draw_series(LineSeries::new(line, &color))
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    draw_legend(&mut chart)?;
    Ok(())
}

fn draw_kind_shares(area: &Area<'_>, sol: &DriveSolution) -> Result<(), String> {
    let kinds = sol.shares_by_kind();
    let mut chart = ChartBuilder::on(area)
        .caption(
            "what each manoeuvre contributed (shares sum to 100 % per angle)",
            (FONT, 14),
        )
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..kinds.len() as f64, 0.0..100.0)
        .map_err(err)?;
    let names: Vec<String> = kinds
        .iter()
        .map(|(k, n, _)| format!("{} ({n})", k.as_str()))
        .collect();
    chart
        .configure_mesh()
        .x_labels(kinds.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x - i as f64 - 0.5).abs() < 0.01 && i < names.len() {
                names[i].clone()
            } else {
                String::new()
            }
        })
        .y_desc("share, %")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    for (i, (name, color)) in ANGLE_COLOURS.into_iter().enumerate() {
        chart
            .draw_series(kinds.iter().enumerate().map(|(k, (_, _, share))| {
                let x0 = k as f64 + 0.15 + 0.24 * i as f64;
                Rectangle::new([(x0, 0.0), (x0 + 0.22, share[i] * 100.0)], color.filled())
            }))
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 12, y + 4)], color.filled()));
    }
    draw_legend(&mut chart)?;
    Ok(())
}
