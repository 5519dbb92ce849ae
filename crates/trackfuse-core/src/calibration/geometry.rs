//! Geometry building blocks: least-squares plane and circle fits of 3D
//! points, the target frame from three points (the paper's eq. 8) and the
//! least-squares fit of a rotation (Wahba / Kabsch, by the SVD).

use crate::conventions::nearest_rotation;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// A least-squares plane through points.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneFit {
    pub centroid: Vector3<f64>,
    /// Unit normal; its sign is arbitrary (the caller signs it).
    pub normal: Vector3<f64>,
    /// Signed distance of each point from the plane, along `normal`.
    pub residuals: Vec<f64>,
    pub rms: f64,
}

/// Fits the plane minimising the sum of squared orthogonal distances: the
/// normal is the eigenvector of the smallest eigenvalue of the scatter
/// matrix. `None` for fewer than three points or points on a line.
pub fn fit_plane(points: &[Vector3<f64>]) -> Option<PlaneFit> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as f64;
    let centroid = points.iter().sum::<Vector3<f64>>() / n;
    let mut scatter = Matrix3::zeros();
    for p in points {
        let d = p - centroid;
        scatter += d * d.transpose();
    }
    let eig = SymmetricEigen::new(scatter);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (smallest, middle, largest) = (order[0], order[1], order[2]);
    // Collinear (or coincident) points: the two smallest eigenvalues vanish.
    let spread = eig.eigenvalues[middle] > 1e-12 * eig.eigenvalues[largest].max(f64::MIN_POSITIVE);
    if !spread {
        return None;
    }
    let normal = eig.eigenvectors.column(smallest).normalize();
    let residuals: Vec<f64> = points.iter().map(|p| (p - centroid).dot(&normal)).collect();
    let rms = (residuals.iter().map(|r| r * r).sum::<f64>() / n).sqrt();
    Some(PlaneFit {
        centroid,
        normal,
        residuals,
        rms,
    })
}

/// A least-squares circle in 3D.
#[derive(Debug, Clone, PartialEq)]
pub struct CircleFit {
    pub centre: Vector3<f64>,
    /// Unit normal of the circle's plane (sign as `fit_plane` gave it).
    pub normal: Vector3<f64>,
    pub radius: f64,
    /// Orthonormal in-plane basis with `basis[0] x basis[1] = normal`.
    pub basis: [Vector3<f64>; 2],
    /// Coordinates of each point in `basis`, relative to `centre`.
    pub in_plane: Vec<[f64; 2]>,
    /// In-plane distance of each point from the circle (outward positive).
    pub radial_residuals: Vec<f64>,
    /// Distance of each point from the plane, along `normal`.
    pub normal_residuals: Vec<f64>,
    /// RMS of the 3D distances of the points from the circle.
    pub rms: f64,
}

impl CircleFit {
    /// Angle of each point about `+normal` (atan2 in the in-plane basis).
    pub fn polar_angles(&self) -> Vec<f64> {
        self.in_plane.iter().map(|q| q[1].atan2(q[0])).collect()
    }

    /// Total signed angle turned about `+normal` going through the points
    /// in order (each step taken as the shorter way round).
    pub fn turned_angle(&self) -> f64 {
        let a = self.polar_angles();
        a.windows(2)
            .map(|w| super::stats::wrap_pi(w[1] - w[0]))
            .sum()
    }
}

/// Fits a circle to 3D points: the least-squares plane, then in that plane
/// an algebraic (Kasa) fit refined by Gauss-Newton on the geometric
/// distances. `None` for fewer than three points or collinear points.
pub fn fit_circle(points: &[Vector3<f64>]) -> Option<CircleFit> {
    let plane = fit_plane(points)?;
    let normal = plane.normal;
    // In-plane basis: any unit vector orthogonal to the normal.
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = (helper - normal * normal.dot(&helper)).normalize();
    let e2 = normal.cross(&e1);
    let q: Vec<[f64; 2]> = points
        .iter()
        .map(|p| {
            let d = p - plane.centroid;
            [d.dot(&e1), d.dot(&e2)]
        })
        .collect();
    // Kasa: u^2 + v^2 + D u + E v + F = 0 in least squares.
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for &[u, v] in &q {
        let row = Vector3::new(u, v, 1.0);
        ata += row * row.transpose();
        atb += row * -(u * u + v * v);
    }
    let sol = ata.lu().solve(&atb)?;
    let (mut a, mut b) = (-0.5 * sol.x, -0.5 * sol.y);
    let mut r = (a * a + b * b - sol.z).max(0.0).sqrt();
    // Geometric refinement: minimise sum (|q - c| - r)^2 over (a, b, r).
    for _ in 0..20 {
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for &[u, v] in &q {
            let (du, dv) = (u - a, v - b);
            let d = du.hypot(dv);
            if d < 1e-300 {
                continue;
            }
            let j = Vector3::new(-du / d, -dv / d, -1.0);
            let res = d - r;
            jtj += j * j.transpose();
            jtr += j * res;
        }
        let Some(step) = jtj.lu().solve(&-jtr) else {
            break;
        };
        a += step.x;
        b += step.y;
        r += step.z;
        if step.norm() <= 1e-15 * (1.0 + r.abs()) {
            break;
        }
    }
    let centre = plane.centroid + e1 * a + e2 * b;
    let in_plane: Vec<[f64; 2]> = q.iter().map(|&[u, v]| [u - a, v - b]).collect();
    let radial_residuals: Vec<f64> = in_plane.iter().map(|&[u, v]| u.hypot(v) - r).collect();
    let normal_residuals = plane.residuals;
    let n = points.len() as f64;
    let rms = (radial_residuals
        .iter()
        .zip(&normal_residuals)
        .map(|(x, y)| x * x + y * y)
        .sum::<f64>()
        / n)
        .sqrt();
    Some(CircleFit {
        centre,
        normal,
        radius: r,
        basis: [e1, e2],
        in_plane,
        radial_residuals,
        normal_residuals,
        rms,
    })
}

/// The paper's eq. 8 construction: axes of the frame defined by three points
/// (x along `x_pt - o`, z normal to the three points' plane, y = z x x), as
/// the columns of the returned matrix. For measured points in n these
/// columns are the target axes written in n, i.e. `C_t^n` when the target
/// points lie as in Table 1; the paper's `C_n^t` is its transpose. `None`
/// when the points are (nearly) collinear or coincident.
pub fn three_point_axes(
    o: &Vector3<f64>,
    x_pt: &Vector3<f64>,
    y_pt: &Vector3<f64>,
) -> Option<Matrix3<f64>> {
    let dx = x_pt - o;
    let dy = y_pt - o;
    let nx = dx.norm();
    if nx < 1e-300 {
        return None;
    }
    let x = dx / nx;
    let zc = x.cross(&dy);
    let nz = zc.norm();
    if nz < 1e-9 * dy.norm().max(1e-300) {
        return None;
    }
    let z = zc / nz;
    let y = z.cross(&x);
    Some(Matrix3::from_columns(&[x, y, z]))
}

/// The rotation `R` minimising `sum w_i |to_i - R from_i|^2` (Wahba's
/// problem), by the SVD of `sum w_i to_i from_i^T`. Also returns the
/// singular values of that matrix (descending), so callers can see how well
/// the vectors determine the rotation (one vanishing value: the vectors are
/// all parallel). `None` without vectors.
pub fn fit_rotation(
    from: &[Vector3<f64>],
    to: &[Vector3<f64>],
    weights: Option<&[f64]>,
) -> Option<(Matrix3<f64>, [f64; 3])> {
    if from.is_empty() || from.len() != to.len() {
        return None;
    }
    let mut h = Matrix3::zeros();
    for (i, (f, t)) in from.iter().zip(to).enumerate() {
        let w = weights.map_or(1.0, |w| w[i]);
        h += t * f.transpose() * w;
    }
    let mut s: Vec<f64> = h.singular_values().iter().copied().collect();
    s.sort_by(|a, b| b.total_cmp(a));
    let rotation = nearest_rotation(&h).rotation;
    Some((rotation, [s[0], s[1], s[2]]))
}

/// A rigid-body fit of measured points to a model.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFit {
    /// `measured ~ rotation * model + translation`.
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    /// `measured_i - (rotation * model_i + translation)`.
    pub residuals: Vec<Vector3<f64>>,
    /// Sum of the squared residual lengths.
    pub sum_sq: f64,
}

/// Kabsch: the least-squares rigid motion taking `model` points onto
/// `measured` points. `None` for fewer than three points or collinear points.
pub fn fit_frame(model: &[Vector3<f64>], measured: &[Vector3<f64>]) -> Option<FrameFit> {
    if model.len() < 3 || model.len() != measured.len() {
        return None;
    }
    let n = model.len() as f64;
    let cm = model.iter().sum::<Vector3<f64>>() / n;
    let cd = measured.iter().sum::<Vector3<f64>>() / n;
    let from: Vec<Vector3<f64>> = model.iter().map(|p| p - cm).collect();
    let to: Vec<Vector3<f64>> = measured.iter().map(|p| p - cd).collect();
    let (rotation, s) = fit_rotation(&from, &to, None)?;
    let spread = s[1] > 1e-9 * s[0];
    if !spread {
        return None;
    }
    let translation = cd - rotation * cm;
    let residuals: Vec<Vector3<f64>> = model
        .iter()
        .zip(measured)
        .map(|(m, d)| d - (rotation * m + translation))
        .collect();
    let sum_sq = residuals.iter().map(|r| r.norm_squared()).sum();
    Some(FrameFit {
        rotation,
        translation,
        residuals,
        sum_sq,
    })
}

/// Covariance (in the model frame, per unit variance of each point
/// coordinate) of the small rotation `e` in `R exp(e)` that a Kabsch fit of
/// these model points estimates, for isotropic independent point noise:
/// the inverse of `sum_i (|c_i|^2 I - c_i c_i^T)`, `c_i` the centred points.
pub fn frame_fit_rotation_covariance(model: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    let n = model.len() as f64;
    let c = model.iter().sum::<Vector3<f64>>() / n;
    let mut info = Matrix3::zeros();
    for p in model {
        let d = p - c;
        info += Matrix3::identity() * d.norm_squared() - d * d.transpose();
    }
    info.try_inverse()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::so3;
    use crate::conventions::rotation_angle_between;

    fn circle_points(
        centre: Vector3<f64>,
        normal: Vector3<f64>,
        r: f64,
        n: usize,
        step: f64,
    ) -> Vec<Vector3<f64>> {
        let normal = normal.normalize();
        let e1 = normal.cross(&Vector3::new(0.2, 0.9, 0.1)).normalize();
        let e2 = normal.cross(&e1);
        (0..n)
            .map(|k| {
                let a = 0.3 + step * k as f64;
                centre + (e1 * a.cos() + e2 * a.sin()) * r
            })
            .collect()
    }

    #[test]
    fn plane_fit_recovers_normal_and_distances() {
        let pts = circle_points(
            Vector3::new(4.0, -1.0, 0.5),
            Vector3::new(0.1, 0.2, 1.0),
            0.2,
            10,
            0.5,
        );
        let fit = fit_plane(&pts).unwrap();
        let truth = Vector3::new(0.1, 0.2, 1.0).normalize();
        assert!(fit.normal.cross(&truth).norm() < 1e-12);
        assert!(fit.rms < 1e-12);
        let mut shifted = pts.clone();
        shifted[3] += truth * 1e-3;
        let fit = fit_plane(&shifted).unwrap();
        let s = fit.normal.dot(&truth).signum();
        assert!(fit.residuals[3] * s > 5e-4);
    }

    #[test]
    fn plane_fit_rejects_collinear_points() {
        let pts: Vec<_> = (0..5)
            .map(|k| Vector3::new(1.0, 2.0, 3.0) * k as f64)
            .collect();
        assert!(fit_plane(&pts).is_none());
        assert!(fit_plane(&pts[..2]).is_none());
    }

    #[test]
    fn circle_fit_full_and_partial_arcs() {
        let c = Vector3::new(3.0, 1.0, -0.7);
        let nrm = Vector3::new(-0.3, 0.1, 0.95);
        for &(n, step) in &[(40, 9f64.to_radians()), (3, 0.4), (6, 0.1)] {
            let pts = circle_points(c, nrm, 0.15, n, step);
            let fit = fit_circle(&pts).unwrap();
            assert!((fit.centre - c).norm() < 1e-9, "{n}: {:?}", fit.centre - c);
            assert!((fit.radius - 0.15).abs() < 1e-9);
            assert!(fit.rms < 1e-9);
            assert!(fit.normal.cross(&nrm.normalize()).norm() < 1e-9);
            let expected = step * (n - 1) as f64;
            let s = fit.normal.dot(&nrm).signum();
            assert!((fit.turned_angle() * s - expected).abs() < 1e-9);
        }
    }

    #[test]
    fn circle_fit_residuals_point_outward() {
        let mut pts = circle_points(Vector3::zeros(), Vector3::z(), 1.0, 12, 0.5);
        pts[5] *= 1.01;
        let fit = fit_circle(&pts).unwrap();
        let worst = fit
            .radial_residuals
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        assert_eq!(worst, 5);
    }

    #[test]
    fn three_point_axes_is_eq8() {
        // Table 1: the construction gives the identity.
        let f = three_point_axes(
            &Vector3::zeros(),
            &Vector3::new(48.202, 0.0, 0.0),
            &Vector3::new(0.136, 48.055, 0.0),
        )
        .unwrap();
        assert!((f - Matrix3::identity()).amax() < 1e-15);
        // Rotated and shifted points give the rotated axes.
        let r = so3::exp(&Vector3::new(0.3, -1.1, 2.0));
        let t = Vector3::new(1.0, 2.0, 3.0);
        let g = three_point_axes(
            &t,
            &(r * Vector3::new(48.202, 0.0, 0.0) + t),
            &(r * Vector3::new(0.136, 48.055, 0.0) + t),
        )
        .unwrap();
        assert!((g - r).amax() < 1e-12);
        assert!(three_point_axes(&t, &t, &Vector3::x()).is_none());
        assert!(
            three_point_axes(&Vector3::zeros(), &Vector3::x(), &(Vector3::x() * 2.0)).is_none()
        );
    }

    #[test]
    fn kabsch_recovers_a_rigid_motion_and_reports_residuals() {
        let model = [
            Vector3::zeros(),
            Vector3::new(0.048202, 0.0, 0.0),
            Vector3::new(0.000136, 0.048055, 0.0),
        ];
        let r = so3::exp(&Vector3::new(-0.7, 0.4, 2.9));
        let t = Vector3::new(4.0, -2.0, 0.3);
        let mut measured: Vec<_> = model.iter().map(|m| r * m + t).collect();
        let fit = fit_frame(&model, &measured).unwrap();
        assert!(rotation_angle_between(&fit.rotation, &r) < 1e-12);
        assert!((fit.translation - t).norm() < 1e-12);
        assert!(fit.sum_sq < 1e-24);
        // A point moved along the line o-x changes a distance: visible.
        let dir = (measured[1] - measured[0]).normalize();
        measured[1] += dir * 1e-4;
        let fit = fit_frame(&model, &measured).unwrap();
        assert!(fit.sum_sq.sqrt() > 5e-5);
    }

    #[test]
    fn wahba_reports_rank() {
        let r = so3::exp(&Vector3::new(0.1, 0.2, 0.3));
        let from = [Vector3::x(), Vector3::x() * 2.0];
        let to: Vec<_> = from.iter().map(|v| r * v).collect();
        let (_, s) = fit_rotation(&from, &to, None).unwrap();
        assert!(s[1] < 1e-12 * s[0]);
        let from = [Vector3::x(), Vector3::y()];
        let to: Vec<_> = from.iter().map(|v| r * v).collect();
        let (rot, s) = fit_rotation(&from, &to, None).unwrap();
        assert!(s[1] > 0.5);
        assert!(rotation_angle_between(&rot, &r) < 1e-12);
    }

    #[test]
    fn frame_fit_covariance_of_table1_target() {
        let model = [
            Vector3::zeros(),
            Vector3::new(0.048202, 0.0, 0.0),
            Vector3::new(0.000136, 0.048055, 0.0),
        ];
        let cov = frame_fit_rotation_covariance(&model).unwrap();
        // About 1 / (48 mm) per unit noise in each direction, a little more
        // about the in-plane axes than about the normal.
        assert!(cov[(2, 2)] < cov[(0, 0)] && cov[(2, 2)] < cov[(1, 1)]);
        assert!(cov[(0, 0)].sqrt() > 20.0 && cov[(0, 0)].sqrt() < 60.0);
    }
}
