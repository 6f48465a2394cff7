//! Self-consistency of the sensors on a goniometer session's unreferenced
//! rows (issue 11, docs/accuracy.md section 13): the trunk is one rigid
//! body, so between and after the holds every sensor's corrected angle
//! `θ̂_k(t) = c_k + G_k a_k + X_k b_k + L_k ρ_k` should agree with every
//! other's, although no reference says what the angle is.
//!
//! The term added to the prior's ridge ([`super::prior`]) is the weighted
//! variance of the corrected angles about their eq. (8) mean,
//! `λ_c Σ_t Σ_k w_k (θ̂_k(t) − Σ_j w_j θ̂_j(t))²`: symmetric (no reference
//! sensor), blind to a common offset and nearly blind to a common gain or
//! lag (the sensors' angles and rates are nearly equal, so shifting every
//! `G_k` or `L_k` alike barely moves them apart: that part stays with the
//! prior and the holds), and a sensor enters it as it enters the fused
//! output. It shows the sensors'
//! *relative* gain and lag: a transition at 30°/s with lags 0.05 s apart
//! puts them ~1.5° apart. As a quadratic form in `θ` it needs only the Gram
//! statistics of the rows, no reference.
//!
//! Its weight: the same noise per independent observation as the holds,
//! counting rows as [`super::prior`]'s `eb_strength` does (a hold is one
//! observation; so is a transition, or a hold's remainder): in the ridge's
//! units, `λ_c = (rows / groups) · (g_c / n_c)`.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::stats::{GramStats, Layout};
use super::types::{Axis, SensorMask};

/// Which of a goniometer session's rows enter the consistency term.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConsistencyRows {
    /// The rows with no posture label: the moves between holds.
    Transitions,
    /// Every row of the selected trials that is not a training row: the
    /// transitions and the unused remainder of each hold (its goniometer
    /// target ignored).
    Unreferenced,
}

impl ConsistencyRows {
    pub const ALL: [ConsistencyRows; 2] =
        [ConsistencyRows::Transitions, ConsistencyRows::Unreferenced];

    pub fn name(self) -> &'static str {
        match self {
            ConsistencyRows::Transitions => "transitions",
            ConsistencyRows::Unreferenced => "unreferenced",
        }
    }
}

/// The mean each sensor's corrected angle is held to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConsistencyMean {
    /// The eq. (8) weighted mean, each sensor weighted as it is fused: a
    /// sensor without weight is neither held nor holds (with one fused
    /// sensor the term is 0).
    #[default]
    Weighted,
    /// The unweighted mean of all sensors: one without eq. (8) weight is
    /// held by its prior and this term only, and so is a reference for the
    /// fused ones (docs/accuracy.md section 13, candidate V).
    Uniform,
}

impl ConsistencyMean {
    pub const ALL: [ConsistencyMean; 2] = [ConsistencyMean::Weighted, ConsistencyMean::Uniform];

    pub fn name(self) -> &'static str {
        match self {
            ConsistencyMean::Weighted => "weighted",
            ConsistencyMean::Uniform => "uniform",
        }
    }
}

/// How the term's weight is set beside the holds'.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConsistencyWeight {
    /// The same noise per independent observation as the holds: one
    /// transition weighs as much as one hold.
    #[default]
    PerObservation,
    /// That, times the measured ratio of the noise per row: the eq. (8)
    /// residual variance on the hold rows over the term's value per row at
    /// the prior's mean corrections (docs/accuracy.md section 13, W).
    NoiseRatio,
}

impl ConsistencyWeight {
    pub const ALL: [ConsistencyWeight; 2] = [
        ConsistencyWeight::PerObservation,
        ConsistencyWeight::NoiseRatio,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ConsistencyWeight::PerObservation => "per_observation",
            ConsistencyWeight::NoiseRatio => "noise_ratio",
        }
    }
}

/// Floors of the noise ratio's two variances, degrees².
const HOLD_NOISE_FLOOR_DEG2: f64 = 0.1;
const CONSISTENCY_NOISE_FLOOR_DEG2: f64 = 0.01;

/// The consistency rows of a calibration, as statistics (their reference
/// features unused), stored with the fusions so that refits on fewer
/// sensors use them as the calibration did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Consistency {
    pub rows: ConsistencyRows,
    /// Absent in documents of the weighted form.
    #[serde(default, skip_serializing_if = "is_weighted")]
    pub about: ConsistencyMean,
    /// Absent in documents of the per-observation rule.
    #[serde(default, skip_serializing_if = "is_per_observation")]
    pub weight_rule: ConsistencyWeight,
    /// A multiplier of the stated weight rule (1 unless asked otherwise; a
    /// diagnostic of docs/accuracy.md section 13).
    pub scale: f64,
    /// Independent observations among them: maximal runs of rows of one
    /// kind (a transition, a hold's remainder).
    pub groups: usize,
    pub stats: GramStats,
}

fn is_weighted(m: &ConsistencyMean) -> bool {
    *m == ConsistencyMean::Weighted
}

fn is_per_observation(w: &ConsistencyWeight) -> bool {
    *w == ConsistencyWeight::PerObservation
}

impl Consistency {
    /// `λ_c` beside hold statistics of `rows` rows in `groups` holds.
    pub(super) fn weight(&self, rows: usize, groups: usize) -> f64 {
        if self.stats.rows == 0 || groups == 0 {
            return 0.0;
        }
        self.scale * (rows as f64 / groups as f64) * (self.groups as f64 / self.stats.rows as f64)
    }

    /// The factor [`ConsistencyWeight::NoiseRatio`] puts on the weight:
    /// `σ²_h / σ²_c` from the holds' eq. (8) residual per row
    /// (`hold_mse`) and the form `C` at the prior's mean `mu` per row
    /// (1 under the per-observation rule).
    pub(super) fn noise_factor(
        &self,
        hold_mse: f64,
        form: &DMatrix<f64>,
        mu: &DVector<f64>,
    ) -> f64 {
        match self.weight_rule {
            ConsistencyWeight::PerObservation => 1.0,
            ConsistencyWeight::NoiseRatio => {
                let per_row = mu.dot(&(form * mu)) / self.stats.rows.max(1) as f64;
                hold_mse.max(HOLD_NOISE_FLOOR_DEG2) / per_row.max(CONSISTENCY_NOISE_FLOOR_DEG2)
            }
        }
    }

    /// The quadratic form `C` of the consistency term in the per-sensor
    /// corrections `θ = (θ_a)_a`, `θ_a = (c_a, G_a, X_a, L_a)` of the
    /// sensors of `mask` (in mask order) with eq. (8) weights `w` (or
    /// uniform ones, [`ConsistencyMean::Uniform`]):
    /// `Σ_t Σ_a w_a (u_a − Σ_b w_b u_b)² = θᵀ C θ` with `u_a = z_aᵀ θ_a`,
    /// i.e. the blocks `C_ab = (δ_ab w_a − w_a w_b) Σ_t z_a z_bᵀ`.
    pub(super) fn form(
        &self,
        layout: Layout,
        axis: Axis,
        mask: SensorMask,
        w: &DVector<f64>,
    ) -> DMatrix<f64> {
        let present: Vec<usize> = mask.indices().filter(|&k| k < layout.n).collect();
        let idx: Vec<usize> = present
            .iter()
            .flat_map(|&k| {
                [
                    0,
                    layout.angle(axis, k),
                    layout.angle(axis.other(), k),
                    layout.sensor_rate(axis, k),
                ]
            })
            .collect();
        let s = self.stats.sub_matrix(&idx);
        // Normalised, so that the form is blind to a common offset exactly.
        let wn: Vec<f64> = match self.about {
            ConsistencyMean::Weighted => {
                let total: f64 = w.iter().sum();
                w.iter().map(|v| v / total).collect()
            }
            ConsistencyMean::Uniform => vec![1.0 / present.len() as f64; present.len()],
        };
        DMatrix::from_fn(idx.len(), idx.len(), |i, j| {
            let (a, b) = (i / 4, j / 4);
            let delta = if a == b { wn[a] } else { 0.0 };
            (delta - wn[a] * wn[b]) * s[(i, j)]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::types::MAX_SENSORS;
    use crate::fusion::{FusionTrainingSet, StreamState};
    use rand::{Rng, SeedableRng};

    /// Moves of three sensors (gains, lags per sensor) as consistency rows.
    fn moves(n: usize, seed: u64) -> Consistency {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut set = FusionTrainingSet::new(n, true).unwrap();
        let mut state = StreamState::default();
        for i in 0..600 {
            let t = i as f64 * 0.01;
            let th = 20.0 * (1.3 * t).sin();
            let mut angles = [[0.0; 2]; MAX_SENSORS];
            for a in angles.iter_mut().take(n) {
                *a = [
                    th + rng.random_range(-1.0..1.0),
                    rng.random_range(-5.0..5.0),
                ];
            }
            let all = SensorMask::all(n);
            let rate = state.update(t, all, &angles);
            let own = state.sensor_rates(all);
            set.push(0, &angles, rate, &own, Default::default());
        }
        Consistency {
            rows: ConsistencyRows::Transitions,
            about: ConsistencyMean::Weighted,
            weight_rule: ConsistencyWeight::PerObservation,
            scale: 1.0,
            groups: 1,
            stats: set.total(),
        }
    }

    proptest::proptest! {
        /// The form is the weighted variance of the corrected angles: it is
        /// positive semi-definite and exactly blind to a common offset.
        #[test]
        fn the_form_is_psd_and_blind_to_a_common_offset(
            raw in proptest::collection::vec(0.05f64..1.0, 3),
            theta in proptest::collection::vec(-2.0f64..2.0, 12),
            offset in -5.0f64..5.0,
            seed in 0u64..100,
        ) {
            let c = moves(3, seed);
            let layout = Layout { n: 3, sensor_rates: true };
            let w = DVector::from_vec(raw);
            let form = c.form(layout, Axis::Pitch, SensorMask::all(3), &w);
            let th = DVector::from_vec(theta);
            let q = |v: &DVector<f64>| v.dot(&(&form * v));
            proptest::prop_assert!(q(&th) >= -1e-6 * form.norm());
            let common = DVector::from_iterator(12, (0..12).map(|i| if i % 4 == 0 { offset } else { 0.0 }));
            let moved = &th + &common;
            let scale = 1.0 + q(&th).abs();
            proptest::prop_assert!((q(&moved) - q(&th)).abs() < 1e-6 * scale * form.norm().max(1.0));
        }
    }

    /// Two sensors on rigid tissue (gain 1) lagging the trunk by 0.05 s and
    /// 0.20 s: five static holds (rates 0) with the goniometer reference,
    /// and four moves between them without one.
    fn holds_and_moves(seed: u64) -> (crate::fusion::FusionTrainingSet, Consistency) {
        const LAGS: [f64; 2] = [0.05, 0.20];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let poses = [0.0, 30.0, -20.0, 25.0, -25.0];
        let mut holds = FusionTrainingSet::new(2, true).unwrap();
        let mut moves = FusionTrainingSet::new(2, true).unwrap();
        let mut state = StreamState::default();
        let all = SensorMask::all(2);
        let mut t = 0.0;
        for (g, w) in poses.windows(2).enumerate() {
            // A minimum-jerk move of 2 s from w[0] to w[1], then a 2.5 s hold.
            let th = |s: f64| {
                let u = (s / 2.0).clamp(0.0, 1.0);
                w[0] + (w[1] - w[0]) * u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
            };
            for i in 0..450 {
                let s = i as f64 * 0.01;
                let mut angles = [[0.0; 2]; MAX_SENSORS];
                for (k, lag) in LAGS.into_iter().enumerate() {
                    let e: f64 = rng.random_range(-0.2..0.2);
                    angles[k] = [th(s - lag) + e, 0.5 * th(s - lag) + e];
                }
                let rate = state.update(t, all, &angles);
                let own = state.sensor_rates(all);
                if s < 2.0 {
                    moves.push(g as u32, &angles, rate, &own, Default::default());
                } else if s > 2.5 {
                    // Still (rates 0: a hold shows no lag); the reference
                    // is the pose held.
                    let r = crate::units::TrunkAngles::new(w[1], 0.5 * w[1]);
                    let still = [[0.0; 2]; MAX_SENSORS];
                    holds.push(g as u32, &angles, [0.0; 2], &still, r);
                }
                t += 0.01;
            }
        }
        let c = Consistency {
            rows: ConsistencyRows::Transitions,
            about: ConsistencyMean::Weighted,
            weight_rule: ConsistencyWeight::PerObservation,
            scale: 1.0,
            groups: 4,
            stats: moves.total(),
        };
        (holds, c)
    }

    /// What the holds cannot show, the transitions do: with the holds alone
    /// each lag term stays at the prior's (0.1 s for both), with the moves
    /// the *relative* lag L_2 − L_1 is the true 0.15 s (within 15 %). The
    /// common part is only weakly held by the moves (every common lag fits
    /// them to first order): it stays within the prior's spread (0.2 s),
    /// though not at its mean (measured on pitch: −0.06 s against 0.1 s).
    #[test]
    fn transitions_recover_a_relative_lag_the_holds_leave_at_the_prior() {
        use crate::fusion::prior::{AxisPrior, Moments, SitePrior, fit_toward_prior};
        let (holds, c) = holds_and_moves(3);
        let total = holds.total();
        let m = |mean, sd| Moments { mean, sd };
        let site = SitePrior {
            intercept_deg: m(0.0, 0.5),
            gain: m(1.0, 0.1),
            cross: m(0.0, 0.1),
            rate_s: m(0.1, 0.2),
        };
        let prior = AxisPrior {
            calibrations: 3,
            sensor: vec![site; 2],
        };
        let w = DVector::from_vec(vec![0.5, 0.5]);
        let groups = 4;
        let kappa = crate::fusion::prior::eb_strength(0.1, total.rows, groups);
        let lambda = c.weight(total.rows, groups);
        let full = SensorMask::all(2);
        let layout = holds.layout;
        for axis in Axis::BOTH {
            let fit = |c| fit_toward_prior(&total, layout, axis, full, &prior, &w, kappa, c);
            // [c, a_1, a_2, b_1, b_2, ρ_1, ρ_2]; L_k = β_ρk / w_k.
            let lags = |beta: DVector<f64>| [beta[5] / w[0], beta[6] / w[1]];
            let alone = lags(fit(None).unwrap());
            for l in alone {
                assert!((l - 0.1).abs() < 1e-9, "{alone:?}");
            }
            let with = lags(fit(Some((&c, lambda))).unwrap());
            let relative = with[1] - with[0];
            assert!((relative - 0.15).abs() < 0.15 * 0.15, "{axis:?}: {with:?}");
            let common = 0.5 * (with[0] + with[1]);
            assert!((common - 0.1).abs() < 0.2, "{axis:?}: {with:?}");
        }
    }

    #[test]
    fn the_weight_counts_independent_observations_as_the_holds_do() {
        let mut c = moves(2, 1);
        // 600 rows as one observation beside 5 holds of 250 rows: one
        // transition weighs as much as one hold.
        let w = c.weight(1250, 5);
        assert!((w - 250.0 / 600.0).abs() < 1e-12, "{w}");
        c.scale = 3.0;
        assert!((c.weight(1250, 5) - 3.0 * 250.0 / 600.0).abs() < 1e-12);
        assert_eq!(c.weight(1250, 0), 0.0);
        c.stats.rows = 0;
        assert_eq!(c.weight(1250, 5), 0.0);
    }

    /// The noise ratio: 1 under the per-observation rule; else the holds'
    /// residual variance per row (floored at 0.1) over the form's value per
    /// row at the prior mean (floored at 0.01).
    #[test]
    fn the_noise_ratio_is_the_two_variances_per_row() {
        let mut c = moves(2, 2);
        let layout = Layout {
            n: 2,
            sensor_rates: true,
        };
        let w = DVector::from_vec(vec![0.5, 0.5]);
        let form = c.form(layout, Axis::Pitch, SensorMask::all(2), &w);
        // Sensor 2's gain 1.1 against sensor 1's 1: a disagreement of 0.1 a.
        let mu = DVector::from_vec(vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.1, 0.0, 0.0]);
        let per_row = mu.dot(&(&form * &mu)) / c.stats.rows as f64;
        assert!(per_row > 0.01, "{per_row}");
        assert_eq!(c.noise_factor(9.0, &form, &mu), 1.0);
        c.weight_rule = ConsistencyWeight::NoiseRatio;
        assert!((c.noise_factor(9.0, &form, &mu) - 9.0 / per_row).abs() < 1e-9);
        assert!((c.noise_factor(0.01, &form, &mu) - 0.1 / per_row).abs() < 1e-9);
        let rigid = DVector::from_vec(vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
        // Identical sensors' angles differ by their noise only; the floor
        // keeps the ratio finite whatever.
        assert!(c.noise_factor(9.0, &form, &rigid) <= 9.0 / 0.01);
    }
}
