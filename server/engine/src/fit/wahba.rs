//! Wahba's problem: the closed-form rotation that best maps a sensor's
//! gravity directions onto the reference up-vectors, and how well the
//! training data determine it.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::pass::{LANES, Pair};
use super::samples::RotationSamples;

/// How well the training data pin the rotation down.
///
/// `B = Σ u_t â_tᵀ / N` (reference up-vectors against normalised readings).
/// Its singular values are ≈ the spread of the gravity directions: with one
/// posture only, `s2 = s3 = 0` and rotation about gravity is free.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WahbaDiagnostics {
    pub singular_values: [f64; 3],
    /// `s2 / s1`: 0 when the rotation is not identifiable.
    pub conditioning: f64,
}

impl WahbaDiagnostics {
    /// Below this, the rotation about the mean gravity direction is poorly
    /// determined: ≈ an RMS tilt spread under 6° between training postures.
    pub(crate) const WARN_BELOW: f64 = 0.01;

    pub(crate) fn is_poorly_determined(&self) -> bool {
        self.conditioning < Self::WARN_BELOW
    }
}

/// Wahba's problem: the rotation `R` minimising `Σ |u_t − R â_t|²`, by SVD of
/// `B = Σ u_t â_tᵀ` (Markley's solution, with the sign fix for a proper
/// rotation).
pub(crate) fn wahba_rotation(samples: &RotationSamples) -> (Rotation3<f64>, WahbaDiagnostics) {
    // B = Σ u dᵀ, two rows at a time (a last odd row pairs with zeros).
    let s = samples;
    let pair = |v: &[f64], i: usize| Pair([v[i], v.get(i + 1).copied().unwrap_or(0.0)]);
    let mut sums = [Pair::ZERO; 9];
    for i in (0..s.len()).step_by(LANES) {
        let d = [pair(&s.dx, i), pair(&s.dy, i), pair(&s.dz, i)];
        let u = [pair(&s.ux, i), pair(&s.uy, i), pair(&s.uz, i)];
        for (row, ui) in u.iter().enumerate() {
            for (col, dj) in d.iter().enumerate() {
                sums[3 * row + col] += *ui * *dj;
            }
        }
    }
    let mut b = Matrix3::from_fn(|row, col| sums[3 * row + col].total());
    b /= samples.len().max(1) as f64;
    let (r, s) = proper_rotation_of(&b);
    let conditioning = if s[0] > 0.0 { s[1] / s[0] } else { 0.0 };
    (
        Rotation3::from_matrix_unchecked(r),
        WahbaDiagnostics {
            singular_values: s,
            conditioning,
        },
    )
}

/// The proper rotation `R` maximising `tr(Rᵀ B)` and the singular values of
/// `B`, largest first (Markley's solution of Wahba's problem, with the sign
/// fix for a proper rotation).
pub(super) fn proper_rotation_of(b: &Matrix3<f64>) -> (Matrix3<f64>, [f64; 3]) {
    let svd = b.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let s = [
        svd.singular_values[0],
        svd.singular_values[1],
        svd.singular_values[2],
    ];
    // nalgebra does not promise an order: sort the values and columns together.
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| s[j].total_cmp(&s[i]));
    let u = Matrix3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
    let v_t = Matrix3::from_rows(&[v_t.row(order[0]), v_t.row(order[1]), v_t.row(order[2])]);
    let s = [s[order[0]], s[order[1]], s[order[2]]];
    let d = (u.determinant() * v_t.determinant()).signum();
    (
        u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t,
        s,
    )
}
