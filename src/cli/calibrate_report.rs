//! `calibrate --report REPORT.svg`: one SVG page a metrology engineer can
//! read at a glance.
//!
//! 1. The circles traced by o in each turntable phase: the measured points
//!    in the circle's plane and the fitted circle, with the radius, the RMS
//!    distance of the points from it and the b axis misalignment the AHRS
//!    saw.
//! 2. Those circle fits' residuals per step: in-plane (radial) and
//!    out-of-plane, micrometres.
//! 3. Residuals per row of the chosen method's solution: the attitude
//!    residual `log(R_k X S_k^T Y_s^T)` in g (east, north, up; degrees), and
//!    the RMS point residual of each row's rigid fit of the target
//!    (micrometres); rows left out as outliers in red.
//! 4. The per-pose scatter of `C_g^n`'s yaw, pitch and roll about each
//!    station's estimate (the paper's Table 2 figure of merit), with the
//!    claimed 1-sigma band of the estimate.

use super::calibrate_session::ParsedSession;
use nalgebra::{Matrix3, Vector3};
use plotters::coord::Shift;
use plotters::prelude::*;
use trackfuse_core::calibration::geometry::{CircleFit, fit_frame};
use trackfuse_core::calibration::joint::JointSolution;
use trackfuse_core::calibration::paper::{PaperSolution, fit_phase};
use trackfuse_core::calibration::stats::wrap_pi;
use trackfuse_core::calibration::{PoseEstimate, Session, TargetGeometry, so3};
use trackfuse_core::conventions::Table2Angles;

const WIDTH: u32 = 1500;
const HEIGHT: u32 = 1720;
const FONT: &str = "sans-serif";

struct Circle3 {
    label: String,
    circle: CircleFit,
    misalignment_deg: f64,
}

struct RowPoint {
    line: f64,
    /// East, north, up, degrees.
    attitude_deg: Vector3<f64>,
    point_um: f64,
    outlier: bool,
}

struct Scatter {
    name: String,
    poses: usize,
    /// Deviations of yaw, pitch, roll from the station estimate, degrees.
    deviations: Vec<[f64; 3]>,
    sigma_deg: [f64; 3],
}

pub(super) fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// A range around values with a margin, never empty.
/// The legend every chart of the reports has: upper right, framed, on a
/// light ground.
pub(super) fn draw_legend<'a, DB, CT>(chart: &mut ChartContext<'a, DB, CT>) -> Result<(), String>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .label_font((FONT, 11))
        .draw()
        .map_err(err)
}

pub(super) fn range(values: impl Iterator<Item = f64>, symmetric: bool) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return -1.0..1.0;
    }
    if symmetric {
        let m = lo.abs().max(hi.abs()).max(1e-12);
        return -1.15 * m..1.15 * m;
    }
    let pad = ((hi - lo) * 0.08).max(1e-9 * (1.0 + hi.abs()));
    lo - pad..hi + pad
}

fn deviations(per_pose: &[PoseEstimate], estimate: &Table2Angles) -> Vec<[f64; 3]> {
    per_pose
        .iter()
        .map(|p| {
            [
                wrap_pi(p.angles.yaw - estimate.yaw).to_degrees(),
                wrap_pi(p.angles.pitch - estimate.pitch).to_degrees(),
                wrap_pi(p.angles.roll - estimate.roll).to_degrees(),
            ]
        })
        .collect()
}

/// The SVG report for a parsed session and the chosen method's solution.
pub fn render(
    parsed: &ParsedSession,
    target: &TargetGeometry,
    paper: Option<&PaperSolution>,
    joint: Option<&JointSolution>,
) -> Result<String, String> {
    let session = &parsed.session;
    // 1, 2: the circles (the paper's fits, or fitted here for the picture).
    let circles = circles(session, target, paper);
    // 3, 4: residuals per row and per-pose scatter of the chosen method.
    let (method, rows, scatter) = if let Some(j) = joint {
        let (rows, scatter) = joint_rows(session, j);
        ("joint", rows, scatter)
    } else if let Some(p) = paper {
        let (rows, scatter) = paper_rows(session, target, p);
        ("paper", rows, scatter)
    } else {
        return Err("no solution to draw".into());
    };
    let sub = subtitle(paper, joint);
    draw_page(parsed, method, sub, &circles, &rows, &scatter)
}

/// The circles traced in the turntable phases: the paper's fits, or fitted
/// here for the picture.
fn circles(
    session: &Session,
    target: &TargetGeometry,
    paper: Option<&PaperSolution>,
) -> Vec<Circle3> {
    let fits = match paper {
        Some(p) => p.phases.clone(),
        None => session
            .groups()
            .iter()
            .filter(|g| g.phase.is_turntable())
            .filter_map(|g| fit_phase(session, target, g).ok())
            .collect(),
    };
    fits.iter()
        .map(|f| Circle3 {
            label: format!("{} ({})", f.phase, session.stations[f.station]),
            circle: f.circle.clone(),
            misalignment_deg: f.misalignment.to_degrees(),
        })
        .collect()
}

/// The joint solution's residual per row (outliers marked) and per-pose
/// scatter per station.
fn joint_rows(session: &Session, j: &JointSolution) -> (Vec<RowPoint>, Vec<Scatter>) {
    let rows = j
        .residuals
        .iter()
        .map(|r| RowPoint {
            line: session.rows[r.row].line as f64,
            attitude_deg: r.attitude.map(f64::to_degrees),
            point_um: r.point_rms * 1e6,
            outlier: !r.used,
        })
        .collect();
    let scatter = j
        .stations
        .iter()
        .map(|st| Scatter {
            name: session.stations[st.station].clone(),
            poses: st.poses,
            deviations: deviations(&st.per_pose, &st.angles),
            sigma_deg: st.sigma.map(f64::to_degrees),
        })
        .collect();
    (rows, scatter)
}

/// The paper solution's attitude residual and point fit per row, and the
/// per-pose scatter per station.
fn paper_rows(
    session: &Session,
    target: &TargetGeometry,
    p: &PaperSolution,
) -> (Vec<RowPoint>, Vec<Scatter>) {
    let mut c_g_n: Vec<Option<Matrix3<f64>>> = vec![None; session.stations.len()];
    for st in &p.stations {
        c_g_n[st.station] = Some(st.c_g_n);
    }
    let rows = session
        .rows
        .iter()
        .filter_map(|row| {
            let y = c_g_n[row.station]?;
            let s = target.c_t_n_eq8(&row.points)?;
            let r = so3::log(&(row.c_b_g * p.c_t_b * s.transpose() * y));
            let fit = fit_frame(&target.points, &row.points)?;
            Some(RowPoint {
                line: row.line as f64,
                attitude_deg: r.map(f64::to_degrees),
                point_um: (fit.sum_sq / 3.0).sqrt() * 1e6,
                outlier: false,
            })
        })
        .collect();
    let scatter = p
        .stations
        .iter()
        .map(|st| Scatter {
            name: session.stations[st.station].clone(),
            poses: st.poses,
            deviations: deviations(&st.per_pose, &st.angles),
            sigma_deg: st.sigma.map(f64::to_degrees),
        })
        .collect();
    (rows, scatter)
}

/// The line under the title: the AHRS noise and outliers of the joint
/// solution, or the raw matrix's orthogonality of the paper's.
fn subtitle(paper: Option<&PaperSolution>, joint: Option<&JointSolution>) -> String {
    match (joint, paper) {
        (Some(j), _) => format!(
            "AHRS noise from the residuals: tilt {:.4} deg, heading {:.4} deg; {} outlier row(s) left out (red)",
            j.noise.ahrs_tilt.to_degrees(),
            j.noise.ahrs_heading.to_degrees(),
            j.outliers.len()
        ),
        (None, Some(p)) => format!(
            "C_t^b from the circle normals; raw direction-cosine matrix off orthogonal by {:.5}",
            p.orthogonality_residual
        ),
        _ => String::new(),
    }
}

/// The page: the title and `sub`, then the four figures.
fn draw_page(
    parsed: &ParsedSession,
    method: &str,
    sub: String,
    circles: &[Circle3],
    rows: &[RowPoint],
    scatter: &[Scatter],
) -> Result<String, String> {
    let session = &parsed.session;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let parts = root.split_by_breakpoints([] as [i32; 0], [70i32, 500, 800, 1230]);
        let title = format!(
            "trackfuse calibrate --method {method}: {} ({} rows, {} stations)",
            parsed.path.display(),
            session.rows.len(),
            session.stations.len()
        );
        parts[0]
            .draw(&Text::new(title, (15, 12), (FONT, 22).into_font()))
            .map_err(err)?;
        parts[0]
            .draw(&Text::new(sub, (15, 44), (FONT, 15).into_font()))
            .map_err(err)?;
        draw_circles(&parts[1], circles)?;
        draw_circle_residuals(&parts[2], circles)?;
        draw_row_residuals(&parts[3], rows)?;
        draw_scatter(&parts[4], scatter)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

fn draw_circles(area: &Area<'_>, circles: &[Circle3]) -> Result<(), String> {
    let n = circles.len().clamp(1, 3);
    let panels = area.split_evenly((1, n));
    if circles.is_empty() {
        panels[0]
            .draw(&Text::new(
                "no turntable phases in this session",
                (20, 40),
                (FONT, 16).into_font(),
            ))
            .map_err(err)?;
        return Ok(());
    }
    for (panel, c) in panels.iter().zip(circles) {
        let r_mm = c.circle.radius * 1e3;
        let m = 1.2 * r_mm;
        let caption = format!(
            "{}: r {:.3} mm, rms {:.1} um, b axis {:.3} deg off vertical",
            c.label,
            r_mm,
            c.circle.rms * 1e6,
            c.misalignment_deg
        );
        let mut chart = ChartBuilder::on(panel)
            .caption(caption, (FONT, 13))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(55)
            .build_cartesian_2d(-m..m, -m..m)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("in-plane u, mm")
            .y_desc("in-plane v, mm")
            .label_style((FONT, 11))
            .draw()
            .map_err(err)?;
        let fitted: Vec<(f64, f64)> = (0..=360)
            .map(|k| {
                let a = (k as f64).to_radians();
                (r_mm * a.cos(), r_mm * a.sin())
            })
            .collect();
        chart
            .draw_series(LineSeries::new(fitted, &BLUE))
            .map_err(err)?
            .label("fitted circle")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
        chart
            .draw_series(
                c.circle
                    .in_plane
                    .iter()
                    .map(|q| Circle::new((q[0] * 1e3, q[1] * 1e3), 3, RED.filled())),
            )
            .map_err(err)?
            .label("o, measured")
            .legend(|(x, y)| Circle::new((x + 8, y), 3, RED.filled()));
        if let Some(first) = c.circle.in_plane.first() {
            chart
                .draw_series(std::iter::once(Text::new(
                    "first stop",
                    (first[0] * 1e3, first[1] * 1e3),
                    (FONT, 11),
                )))
                .map_err(err)?;
        }
        draw_legend(&mut chart)?;
    }
    Ok(())
}

fn draw_circle_residuals(area: &Area<'_>, circles: &[Circle3]) -> Result<(), String> {
    let n = circles.len().clamp(1, 3);
    let panels = area.split_evenly((1, n));
    for (panel, c) in panels.iter().zip(circles) {
        let radial: Vec<(f64, f64)> = c
            .circle
            .radial_residuals
            .iter()
            .enumerate()
            .map(|(k, v)| (k as f64 + 1.0, v * 1e6))
            .collect();
        let normal: Vec<(f64, f64)> = c
            .circle
            .normal_residuals
            .iter()
            .enumerate()
            .map(|(k, v)| (k as f64 + 1.0, v * 1e6))
            .collect();
        let yr = range(radial.iter().chain(&normal).map(|p| p.1), true);
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{}: circle fit residuals", c.label), (FONT, 13))
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..(radial.len() as f64 + 1.0), yr)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("stop (in step order)")
            .y_desc("residual, um")
            .label_style((FONT, 11))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(radial.clone(), &BLUE))
            .map_err(err)?
            .label("radial (in plane)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
        chart
            .draw_series(radial.iter().map(|&p| Circle::new(p, 2, BLUE.filled())))
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(normal.clone(), &GREEN))
            .map_err(err)?
            .label("out of plane")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], GREEN));
        chart
            .draw_series(normal.iter().map(|&p| Circle::new(p, 2, GREEN.filled())))
            .map_err(err)?;
        draw_legend(&mut chart)?;
    }
    Ok(())
}

fn draw_row_residuals(area: &Area<'_>, rows: &[RowPoint]) -> Result<(), String> {
    let panels = area.split_evenly((1, 2));
    let xr = range(rows.iter().map(|r| r.line), false);
    let yr = range(
        rows.iter()
            .flat_map(|r| r.attitude_deg.iter().copied().collect::<Vec<_>>()),
        true,
    );
    let mut chart = ChartBuilder::on(&panels[0])
        .caption(
            "attitude residual per row, log(R X S^T Y^T) in g",
            (FONT, 14),
        )
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(60)
        .build_cartesian_2d(xr.clone(), yr)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("line in SESSION.csv")
        .y_desc("deg")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    let colours = [
        (BLUE, "east (tilt)"),
        (GREEN, "north (tilt)"),
        (MAGENTA, "up (heading)"),
    ];
    for (axis, (colour, name)) in colours.into_iter().enumerate() {
        chart
            .draw_series(
                rows.iter()
                    .filter(|r| !r.outlier)
                    .map(|r| Circle::new((r.line, r.attitude_deg[axis]), 2, colour.filled())),
            )
            .map_err(err)?
            .label(name)
            .legend(move |(x, y)| Circle::new((x + 8, y), 3, colour.filled()));
    }
    chart
        .draw_series(rows.iter().filter(|r| r.outlier).flat_map(|r| {
            (0..3).map(move |a| Cross::new((r.line, r.attitude_deg[a]), 5, RED.stroke_width(2)))
        }))
        .map_err(err)?
        .label("outlier (left out)")
        .legend(|(x, y)| Cross::new((x + 8, y), 4, RED.stroke_width(2)));
    draw_legend(&mut chart)?;

    let yr = range(rows.iter().map(|r| r.point_um).chain([0.0]), false);
    let mut chart = ChartBuilder::on(&panels[1])
        .caption("rigid fit of the three points per row (RMS)", (FONT, 14))
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, 0.0..yr.end)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("line in SESSION.csv")
        .y_desc("um")
        .label_style((FONT, 11))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(rows.iter().map(|r| {
            let style = if r.outlier {
                RED.filled()
            } else {
                BLUE.filled()
            };
            Circle::new((r.line, r.point_um), if r.outlier { 4 } else { 2 }, style)
        }))
        .map_err(err)?;
    Ok(())
}

fn draw_scatter(area: &Area<'_>, all: &[Scatter]) -> Result<(), String> {
    let panels = area.split_evenly((1, 3));
    // The pose stations when there are any (a turntable-only station's
    // scatter is that of its turntable rows).
    let with_poses: Vec<&Scatter> = all.iter().filter(|s| s.poses > 0).collect();
    let scatter: Vec<&Scatter> = if with_poses.is_empty() {
        all.iter().collect()
    } else {
        with_poses
    };
    let names = ["yaw", "pitch", "roll"];
    let palette = [BLUE, MAGENTA, GREEN, CYAN, BLACK];
    for (a, panel) in panels.iter().enumerate() {
        let total: usize = scatter.iter().map(|s| s.deviations.len()).sum();
        let yr = range(
            scatter.iter().flat_map(|s| {
                s.deviations
                    .iter()
                    .map(move |d| d[a])
                    .chain([s.sigma_deg[a], -s.sigma_deg[a]])
            }),
            true,
        );
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("per-pose {} minus the station's estimate", names[a]),
                (FONT, 14),
            )
            .margin(10)
            .x_label_area_size(32)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..(total as f64 + 1.0), yr)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("pose (stations one after another)")
            .y_desc("deg")
            .label_style((FONT, 11))
            .draw()
            .map_err(err)?;
        let mut x0 = 0.0;
        for (k, s) in scatter.iter().enumerate() {
            let colour = palette[k % palette.len()];
            let x1 = x0 + s.deviations.len() as f64;
            let pts: Vec<(f64, f64)> = s
                .deviations
                .iter()
                .enumerate()
                .map(|(i, d)| (x0 + i as f64 + 1.0, d[a]))
                .collect();
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(err)?
                .label(format!(
                    "{} (estimate +- 1 sigma {:.4} deg)",
                    s.name, s.sigma_deg[a]
                ))
                .legend(move |(x, y)| Circle::new((x + 8, y), 3, colour.filled()));
            for level in [0.0, s.sigma_deg[a], -s.sigma_deg[a]] {
                if level.is_finite() {
                    chart
                        .draw_series(LineSeries::new(
                            vec![(x0 + 0.5, level), (x1 + 0.5, level)],
                            colour.mix(0.6),
                        ))
                        .map_err(err)?;
                }
            }
            x0 = x1;
        }
        draw_legend(&mut chart)?;
    }
    Ok(())
}
