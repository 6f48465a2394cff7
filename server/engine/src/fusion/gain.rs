//! The gain-corrected model (beyond the paper): an offset, free per-sensor
//! gains and optional cross and rate terms, ridge-regularised toward the
//! eq. (8) solution so that an infinite penalty gives back the paper's model.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::consistency::Consistency;
use super::prior::{AxisPrior, fit_toward_prior};
use super::stats::{GramStats, Layout};
use super::types::{Axis, SensorMask};

/// Which terms the gain model uses besides intercept and own-axis sensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainTerms {
    /// Intercept + one common gain on the weighted average: two parameters,
    /// the model a five-hold goniometer session can support.
    Common,
    /// Intercept + free per-sensor weights.
    Offset,
    /// + the other axis' sensor angles.
    Cross,
    /// + cross-terms + the smoothed rate.
    CrossRate,
    /// Intercept + free per-sensor weights + each sensor's own smoothed
    /// rate (tissue lags each site differently: `a_k ≈ g_k(θ − τ_k θ̇)`).
    SensorRate,
    /// + the other axis' sensor angles + each sensor's own smoothed rate.
    CrossSensorRate,
}

impl GainTerms {
    /// The term sets of calibrations before per-sensor rates.
    pub(super) const LEGACY: [GainTerms; 4] = [
        GainTerms::Common,
        GainTerms::Offset,
        GainTerms::Cross,
        GainTerms::CrossRate,
    ];
    /// Every term set, fewest terms first within each family.
    pub(super) const ALL: [GainTerms; 6] = [
        GainTerms::Common,
        GainTerms::Offset,
        GainTerms::Cross,
        GainTerms::CrossRate,
        GainTerms::SensorRate,
        GainTerms::CrossSensorRate,
    ];

    pub(super) fn has_cross(self) -> bool {
        matches!(
            self,
            GainTerms::Cross | GainTerms::CrossRate | GainTerms::CrossSensorRate
        )
    }

    /// Whether the terms have a rate term (common or per sensor).
    pub(super) fn has_rates(self) -> bool {
        self == GainTerms::CrossRate || self.has_sensor_rates()
    }

    /// Whether the terms need each sensor's own rates as features.
    pub(super) fn has_sensor_rates(self) -> bool {
        matches!(self, GainTerms::SensorRate | GainTerms::CrossSensorRate)
    }

    /// Whether statistics of `layout` can fit these terms.
    pub(super) fn fits(self, layout: Layout) -> bool {
        layout.sensor_rates || !self.has_sensor_rates()
    }

    pub(super) fn indices(self, layout: Layout, axis: Axis, mask: SensorMask) -> Vec<usize> {
        let mut idx = vec![0];
        idx.extend(
            mask.indices()
                .filter(|&k| k < layout.n)
                .map(|k| layout.angle(axis, k)),
        );
        if self.has_cross() {
            idx.extend(
                mask.indices()
                    .filter(|&k| k < layout.n)
                    .map(|k| layout.angle(axis.other(), k)),
            );
        }
        if self == GainTerms::CrossRate {
            idx.push(layout.rate(axis));
        }
        if self.has_sensor_rates() {
            idx.extend(
                mask.indices()
                    .filter(|&k| k < layout.n)
                    .map(|k| layout.sensor_rate(axis, k)),
            );
        }
        idx
    }
}

/// The ridge penalties tried by cross-validation (dimensionless: relative to
/// each feature's mean square), plus "infinite" = the weighted model.
pub(super) const GAIN_LAMBDAS: [f64; 11] =
    [1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0];

/// The per-term search (issue 11, round 3): the penalty on the gain and
/// offset terms and, separately, on the rate terms (a rate's coefficient is
/// a lag, seconds, and may need more or less shrinking than a gain).
pub(super) const PER_TERM_BASE_LAMBDAS: [f64; 5] = [1e-3, 0.01, 0.1, 1.0, 10.0];
pub(super) const PER_TERM_RATE_LAMBDAS: [f64; 5] = [1e-4, 1e-3, 0.01, 0.1, 1.0];

/// Floors on a feature's RMS when scaling its penalty, so that a feature the
/// training data never excites (rates in a goniometer hold, roll in a
/// pitch-only session) stays pinned to its prior instead of going free.
const ANGLE_FLOOR_DEG: f64 = 10.0;
const RATE_FLOOR_DEG_S: f64 = 20.0;

/// One axis of a fitted gain model, on the full sensor set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GainAxis {
    pub terms: GainTerms,
    /// The chosen penalty; `None` means infinite: the weighted model. With
    /// a [`Self::prior`], the strength κ of that prior (degrees², see
    /// `fusion::prior`).
    pub lambda: Option<f64>,
    /// The penalty on the rate terms where the per-term search gave them
    /// their own; absent: `lambda` for every term (and in documents written
    /// before it, which therefore fuse exactly as they always did).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_lambda: Option<f64>,
    pub intercept_deg: f64,
    /// Per-sensor coefficient on the own-axis angle.
    pub sensor: Vec<f64>,
    /// Per-sensor coefficient on the other axis' angle (zeros without cross).
    pub cross: Vec<f64>,
    /// Coefficient on the smoothed rate, seconds (0 without the rate term).
    pub rate_s: f64,
    /// Per-sensor coefficient on that sensor's own smoothed rate, seconds;
    /// empty without per-sensor rate terms (and in documents written before
    /// them, which therefore fuse exactly as they always did).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensor_rate_s: Vec<f64>,
    /// The empirical-Bayes prior the coefficients were shrunk toward (terms
    /// `CrossSensorRate`), kept so that refits on fewer sensors shrink the
    /// same way; absent: ridge toward the eq. (8) weights (and in documents
    /// written before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior: Option<AxisPrior>,
}

/// The weighted model as coefficients on the `GainTerms::Offset` features
/// (intercept 0, then the weights).
pub(super) fn weighted_coefs(w: &DVector<f64>) -> DVector<f64> {
    let mut beta = DVector::zeros(1 + w.len());
    for (a, v) in w.iter().enumerate() {
        beta[1 + a] = *v;
    }
    beta
}

/// Ridge fit toward the weighted prior of the model `terms` on the sensors
/// of `mask`; coefficients over `terms.indices(..)` (intercept first, then
/// own-axis sensors in mask order, ...). `rate_lambda`: the rate terms'
/// own penalty (`None`: `lambda`).
#[allow(clippy::too_many_arguments)]
pub(super) fn fit_gain(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    terms: GainTerms,
    mask: SensorMask,
    lambda: f64,
    rate_lambda: Option<f64>,
    prior_weights: &DVector<f64>,
) -> Option<DVector<f64>> {
    if !terms.fits(layout) {
        return None;
    }
    let idx = terms.indices(layout, axis, mask);
    if terms != GainTerms::Common {
        let rate_lambda = rate_lambda.unwrap_or(lambda);
        return fit_ridge(
            stats,
            layout,
            axis,
            &idx,
            [lambda, rate_lambda],
            prior_weights,
        );
    }
    // ā = c + g · Σ w_k a_k: the coefficients are P θ with θ = (c, g) and
    // P = [e_0, (0, w)]; the ridge pulls θ toward (0, 1).
    let m = idx.len();
    let mut p = DMatrix::zeros(m, 2);
    p[(0, 0)] = 1.0;
    for (a, w) in prior_weights.iter().enumerate() {
        p[(1 + a, 1)] = *w;
    }
    let g = p.transpose() * stats.sub_matrix(&idx) * &p;
    let c = p.transpose() * stats.sub_vector(axis, &idx);
    let rows = stats.rows.max(1) as f64;
    let floors = [rows, rows * ANGLE_FLOOR_DEG * ANGLE_FLOOR_DEG];
    let prior = [0.0, 1.0];
    let mut a = g.clone();
    let mut rhs = c;
    for i in 0..2 {
        let d = lambda * g[(i, i)].max(floors[i]);
        a[(i, i)] += d;
        rhs[i] += d * prior[i];
    }
    let theta = a.cholesky()?.solve(&rhs);
    Some(p * theta)
}

/// Ridge regression toward the weighted prior on features `idx` (intercept
/// first, then own-axis sensors in `mask` order, ...); `lambda` = (penalty
/// on the angle and offset terms, penalty on the rate terms).
fn fit_ridge(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    idx: &[usize],
    lambda: [f64; 2],
    prior_weights: &DVector<f64>,
) -> Option<DVector<f64>> {
    let m = idx.len();
    let rows = stats.rows.max(1) as f64;
    let g = stats.sub_matrix(idx);
    let c = stats.sub_vector(axis, idx);
    let mut prior = DVector::zeros(m);
    for (a, v) in prior_weights.iter().enumerate() {
        prior[1 + a] = *v;
    }
    let mut a = g;
    let mut rhs = c;
    for (p, &i) in idx.iter().enumerate() {
        let is_rate = i >= layout.rate(Axis::Pitch);
        let floor = if i == 0 {
            1.0
        } else if is_rate {
            RATE_FLOOR_DEG_S * RATE_FLOOR_DEG_S
        } else {
            ANGLE_FLOOR_DEG * ANGLE_FLOOR_DEG
        };
        let d = lambda[is_rate as usize] * (stats.xtx[i * stats.dim + i]).max(rows * floor);
        a[(p, p)] += d;
        rhs[p] += d * prior[p];
    }
    a.cholesky().map(|ch| ch.solve(&rhs))
}

/// The gain model on sensor subset `mask`, as full-length coefficients;
/// with a `prior`, shrunk toward it with strength `lambda` (terms must then
/// be `CrossSensorRate`) and, with `consistency`, held to the sensors'
/// agreement on unreferenced rows with its weight (docs/accuracy.md §13).
#[allow(clippy::too_many_arguments)]
pub(super) fn gain_axis_for(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    mask: SensorMask,
    terms: GainTerms,
    lambda: Option<f64>,
    rate_lambda: Option<f64>,
    weights: &DVector<f64>,
    prior: Option<&AxisPrior>,
    consistency: Option<(&Consistency, f64)>,
) -> Option<GainAxis> {
    let n = layout.n;
    if prior.is_some() && terms != GainTerms::CrossSensorRate {
        return None;
    }
    let mut out = GainAxis {
        terms,
        lambda,
        rate_lambda: rate_lambda.filter(|_| lambda.is_some() && prior.is_none()),
        intercept_deg: 0.0,
        sensor: vec![0.0; n],
        cross: vec![0.0; n],
        rate_s: 0.0,
        sensor_rate_s: if terms.has_sensor_rates() {
            vec![0.0; n]
        } else {
            Vec::new()
        },
        prior: prior.cloned(),
    };
    let present: Vec<usize> = mask.indices().filter(|&k| k < n).collect();
    let Some(lambda) = lambda else {
        for (a, &k) in present.iter().enumerate() {
            out.sensor[k] = weights[a];
        }
        return Some(out);
    };
    let beta = match prior {
        Some(p) => fit_toward_prior(stats, layout, axis, mask, p, weights, lambda, consistency)?,
        None => fit_gain(
            stats,
            layout,
            axis,
            terms,
            mask,
            lambda,
            rate_lambda,
            weights,
        )?,
    };
    out.intercept_deg = beta[0];
    let m = present.len();
    for (a, &k) in present.iter().enumerate() {
        out.sensor[k] = beta[1 + a];
        if terms.has_cross() {
            out.cross[k] = beta[1 + m + a];
        }
    }
    let mut next = if terms.has_cross() { 1 + 2 * m } else { 1 + m };
    if terms == GainTerms::CrossRate {
        out.rate_s = beta[next];
        next += 1;
    }
    if terms.has_sensor_rates() {
        for (a, &k) in present.iter().enumerate() {
            out.sensor_rate_s[k] = beta[next + a];
        }
    }
    Some(out)
}
