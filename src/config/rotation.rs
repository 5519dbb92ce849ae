//! Rotations as the files write them: 3x3 matrices by rows, checked to be
//! proper rotations within [`ROTATION_TOLERANCE`] and projected onto the
//! exact nearest one (`alignment.c_g_n`, `ahrs.mounting`, the alignment
//! file's matrices).

use nalgebra::Matrix3;

use trackfuse_core::conventions::{nearest_rotation, orthonormality_error};

/// How far from a proper rotation a matrix given in a file may be, as the
/// largest entry of `C^T C - I` and as `|det C - 1|`. Files carry rotations
/// rounded to some digits; anything worse than this is a mistake, not
/// rounding, and is reported rather than silently projected.
pub const ROTATION_TOLERANCE: f64 = 1e-5;

/// The nearest proper rotation to `m`, or `m` itself when it is already at
/// least as orthonormal as that (the SVD rounds in the last bit).
pub(super) fn exact_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let r = nearest_rotation(m).rotation;
    if orthonormality_error(&r) < orthonormality_error(m) {
        r
    } else {
        *m
    }
}

/// Checks that `rows` is a 3x3 proper rotation within
/// [`ROTATION_TOLERANCE`] and returns the exact nearest rotation.
pub(super) fn check_rotation(rows: &[Vec<f64>]) -> Result<Matrix3<f64>, String> {
    if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
        let shape: Vec<String> = rows.iter().map(|r| r.len().to_string()).collect();
        return Err(format!(
            "expected a 3x3 matrix given by rows, [[a, b, c], [d, e, f], [g, h, i]]; found {} rows of [{}] numbers",
            rows.len(),
            shape.join(", ")
        ));
    }
    for (i, r) in rows.iter().enumerate() {
        for (j, x) in r.iter().enumerate() {
            if !x.is_finite() {
                return Err(format!(
                    "row {}, column {} is {x}; expected finite numbers",
                    i + 1,
                    j + 1
                ));
            }
        }
    }
    let m = Matrix3::from_fn(|i, j| rows[i][j]);
    let ortho = orthonormality_error(&m);
    let det = m.determinant();
    let skewed = ortho > ROTATION_TOLERANCE;
    let off = format!(
        "C^T C differs from the identity by up to {ortho:.3e} (at most {ROTATION_TOLERANCE:e} allowed)"
    );
    if det < 0.0 {
        let also = if skewed {
            format!("; also, {off}")
        } else {
            String::new()
        };
        return Err(format!(
            "a reflection, not a rotation: the determinant is {det:.9} (expected 1){also}"
        ));
    }
    if skewed || (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(format!(
            "not a proper rotation: {off}, and the determinant is {det:.9} (expected 1)"
        ));
    }
    Ok(exact_rotation(&m))
}

/// A matrix from its rows.
pub fn rows_to_matrix(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| rows[i][j])
}

/// The rows of a matrix.
pub fn matrix_to_rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}
