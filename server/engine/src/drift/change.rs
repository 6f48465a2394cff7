//! A module's rotation change since its baseline, one recording at a time.
//!
//! A stable module disagrees with its reference by a posture-dependent
//! amount (soft tissue: the gain and cross-coupling of the paper's §2.3
//! differ between sites), so the median disagreement of a recording moves
//! with the day's mix of postures. The baseline recordings after the
//! calibration fit that disagreement as an affine function of the
//! reference's inclination, `d ≈ A·[p, r, 1]` (pitch and roll rows). A
//! later recording's residuals from it are what changed, and a small
//! rotation ω of the module explains them as `e ≈ J(v)·ω` (the Jacobian of
//! eqs. 6–7): a tilt (ω_x, ω_y) shows in every window, a rotation about the
//! vertical (ω_z) only in leans, in proportion to the lean. Fitting ω over
//! the recording's windows sees both; the median disagreement angle barely
//! sees the second.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use super::reference::WindowDiff;

/// Ridge per window on the slopes of `A` and on ω, rad²: (~3°)², so that
/// what a recording's postures cannot determine (slopes without leans, ω_z
/// without leans) shrinks to zero instead of fitting noise, while a
/// recording with leans of 12–30° is barely shrunk.
const RIDGE: f64 = 2.5e-3;

/// Residuals beyond this are down-weighted (Huber), radians (3°).
const HUBER_RAD: f64 = 0.052;

/// Baseline features per window: the reference's pitch and roll, their
/// magnitudes, and 1.
const FEATURES: usize = 5;
type Features = SVector<f64, FEATURES>;

/// The disagreement a stable module shows, fitted on its baseline windows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Baseline {
    /// Rows: pitch and roll difference; columns: [`features`].
    a: [[f64; FEATURES]; 2],
}

/// `[p, r, |p|, |r|, 1]`: a tissue gain that differs leaning one way and
/// the other (flexion vs extension, left vs right) makes the disagreement
/// piecewise linear in the lean, `(g₊ − g)·max(θ, 0) + (g₋ − g)·min(θ, 0)`,
/// which `θ` and `|θ|` span; with `θ` alone the day's mix of forward and
/// backward leans moved the residual of a stable module.
fn features(d: &WindowDiff) -> Features {
    Features::from([d.at[0], d.at[1], d.at[0].abs(), d.at[1].abs(), 1.0])
}

impl Baseline {
    /// Ridge least squares (no penalty on the offsets); `None` without windows.
    pub(super) fn fit(samples: &[WindowDiff]) -> Option<Baseline> {
        if samples.is_empty() {
            return None;
        }
        let n = samples.len() as f64;
        let mut ridge = Features::repeat(RIDGE * n);
        ridge[FEATURES - 1] = 0.0;
        let mut xtx = SMatrix::<f64, FEATURES, FEATURES>::from_diagonal(&ridge);
        let mut xty = [Features::zeros(); 2];
        for d in samples {
            let x = features(d);
            xtx += x * x.transpose();
            for (row, y) in xty.iter_mut().enumerate() {
                *y += x * d.diff[row];
            }
        }
        let inv = xtx.try_inverse()?;
        let rows = xty.map(|y| inv * y);
        Some(Baseline {
            a: rows.map(|r| r.into()),
        })
    }

    pub(super) fn residual(&self, d: &WindowDiff) -> [f64; 2] {
        let x = features(d);
        std::array::from_fn(|row| d.diff[row] - Features::from(self.a[row]).dot(&x))
    }
}

/// A recording's estimated rotation change of one module.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Change {
    /// The module's mounting change as a trunk-frame rotation vector,
    /// radians (`ΔR ≈ I + [ω]×`, the corrected mounting `ΔR·R`). Its
    /// readings rotated by the old mounting then turn by `ΔRᵀ`, so the
    /// direction fit below gives `−ω`.
    pub(super) omega: Vector3<f64>,
    pub(super) windows: usize,
}

impl Change {
    pub(super) fn angle_deg(&self) -> f64 {
        self.omega.norm().to_degrees()
    }
}

/// ω minimising `Σ w·|e − J ω|² + RIDGE·n·|ω|²` over the recording's
/// windows, with Huber weights `w` (a few re-weightings) so that a window
/// caught mid-transient does not pull the estimate.
pub(super) fn estimate(baseline: &Baseline, samples: &[WindowDiff]) -> Option<Change> {
    if samples.is_empty() {
        return None;
    }
    let e: Vec<[f64; 2]> = samples.iter().map(|d| baseline.residual(d)).collect();
    let n = samples.len() as f64;
    let mut omega = Vector3::zeros();
    let mut weights = vec![1.0; samples.len()];
    for _ in 0..4 {
        let mut jtj = Matrix3::from_diagonal_element(RIDGE * n);
        let mut jte = Vector3::zeros();
        for ((d, e), w) in samples.iter().zip(&e).zip(&weights) {
            for (jrow, e) in d.jacobian.iter().zip(e) {
                let j = Vector3::from(*jrow);
                jtj += *w * j * j.transpose();
                jte += *w * j * *e;
            }
        }
        omega = jtj.try_inverse()? * jte;
        for ((d, e), w) in samples.iter().zip(&e).zip(weights.iter_mut()) {
            let r: f64 = (0..2)
                .map(|row| (e[row] - Vector3::from(d.jacobian[row]).dot(&omega)).powi(2))
                .sum::<f64>()
                .sqrt();
            *w = if r <= HUBER_RAD { 1.0 } else { HUBER_RAD / r };
        }
    }
    Some(Change {
        omega: -omega,
        windows: samples.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drift::reference::Reference;
    use crate::drift::test_support::{ideal, rot};
    use crate::inclination::{pitch_of, roll_of};
    use nalgebra::Matrix3 as M3;
    use proptest::prelude::*;

    /// The ideal recording with a tissue gain on sensor 2's tilt (a
    /// posture-dependent disagreement the baseline must absorb), then its
    /// mounting changed by `moved` (its rotated readings turn by `movedᵀ`).
    fn diffs(moved: M3<f64>, tissue_gain: f64) -> Vec<WindowDiff> {
        let (cal, w) = ideal();
        let reference = Reference::new(cal);
        let none = vec![false; 6];
        w.iter()
            .filter_map(|win| {
                let mut dirs = reference.directions(win);
                let d = dirs[2]?;
                let tilt = Vector3::z().cross(&d);
                let ang = tilt.norm().asin() * (tissue_gain - 1.0);
                let d = match nalgebra::Unit::try_new(tilt, 1e-9) {
                    Some(ax) => nalgebra::Rotation3::from_axis_angle(&ax, ang) * d,
                    None => d,
                };
                dirs[2] = Some(moved.transpose() * d);
                reference.compare(&dirs, 2, &none)
            })
            .collect()
    }

    /// The ideal recording with sensor 2's tissue following the trunk with
    /// gain `1 + a` leaning one way and `1 − a` the other, per axis (the
    /// directional-gain tissue), keeping the windows `keep` selects by the
    /// reference's (pitch, roll), and its mounting changed by `moved`.
    fn directional(
        asym: [f64; 2],
        moved: M3<f64>,
        keep: impl Fn([f64; 2]) -> bool,
    ) -> Vec<WindowDiff> {
        use crate::inclination::{Inclination, up_vector};
        use crate::units::Radians;
        let (cal, w) = ideal();
        let reference = Reference::new(cal);
        let none = vec![false; 6];
        w.iter()
            .filter_map(|win| {
                let mut dirs = reference.directions(win);
                let d = dirs[2]?;
                let g = |v: f64, a: f64| v * (1.0 + a * v.signum());
                let tilted = up_vector(Inclination {
                    pitch: Radians(g(pitch_of(&d), asym[0])),
                    roll: Radians(g(roll_of(&d), asym[1])),
                });
                dirs[2] = Some(moved.transpose() * tilted.0);
                let diff = reference.compare(&dirs, 2, &none)?;
                keep(diff.at).then_some(diff)
            })
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// A gain that differs leaning one way and the other leaves a
        /// stable module at no rotation whatever the recording's mix of
        /// postures (only forward or only backward and sideways leans),
        /// and a rotation on top of it is still recovered.
        #[test]
        fn a_directional_tissue_gain_is_absorbed_by_the_baseline(
            ap in 0.08f64..0.2, ar in 0.08f64..0.2, sp in proptest::bool::ANY,
            sr in proptest::bool::ANY, ax in -1.0f64..1.0, ay in -1.0f64..1.0, deg in 2.0f64..8.0,
        ) {
            let asym = [if sp { ap } else { -ap }, if sr { ar } else { -ar }];
            let all = |_: [f64; 2]| true;
            let base = Baseline::fit(&directional(asym, M3::identity(), all)).unwrap();
            for keep in [|at: [f64; 2]| at[0] > -0.05, |at: [f64; 2]| at[0] < 0.05] {
                let same = estimate(&base, &directional(asym, M3::identity(), keep)).unwrap();
                prop_assert!(same.angle_deg() < 0.1, "{same:?}");
            }
            prop_assume!((ax * ax + ay * ay).sqrt() > 0.2);
            let axis = Vector3::new(ax, ay, 0.3).normalize();
            let moved = estimate(&base, &directional(asym, rot(axis, deg), all)).unwrap();
            prop_assert!((moved.angle_deg() - deg).abs() < 0.15 * deg + 0.1, "{moved:?}");
        }

        /// A rotation of the module about any axis, the vertical included,
        /// is recovered from one recording of several postures, on top of a
        /// posture-dependent tissue disagreement the baseline absorbed.
        #[test]
        fn a_rotation_since_the_baseline_is_recovered(
            ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0, deg in 0.5f64..8.0,
            gain in 0.8f64..1.0,
        ) {
            prop_assume!((ax * ax + ay * ay + az * az).sqrt() > 0.2);
            let base = Baseline::fit(&diffs(M3::identity(), gain)).unwrap();
            let same = estimate(&base, &diffs(M3::identity(), gain)).unwrap();
            prop_assert!(same.angle_deg() < 0.05, "{same:?}");
            let axis = Vector3::new(ax, ay, az).normalize();
            let moved = estimate(&base, &diffs(rot(axis, deg), gain)).unwrap();
            let truth = axis * deg.to_radians();
            prop_assert!(
                (moved.omega - truth).norm().to_degrees() < 0.15 * deg + 0.05,
                "{:?} vs {truth:?}", moved.omega
            );
        }
    }

    #[test]
    fn the_vertical_is_unseen_upright_and_shrinks_to_zero() {
        let upright = |m| -> Vec<WindowDiff> {
            diffs(m, 1.0)
                .into_iter()
                .filter(|d| d.at[0].abs() < 0.05 && d.at[1].abs() < 0.05)
                .collect()
        };
        let base = Baseline::fit(&upright(M3::identity())).unwrap();
        let c = estimate(&base, &upright(rot(Vector3::z(), 10.0))).unwrap();
        assert!(c.angle_deg() < 1.0, "{c:?}");
    }
}
