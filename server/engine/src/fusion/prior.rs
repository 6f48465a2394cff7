//! An empirical-Bayes prior for the gain model (issue 11): what *other*
//! recipients' motion-capture calibrations with the same body sites showed.
//!
//! Five goniometer holds pin each sensor's rotation but say little about
//! soft-tissue gain and nothing about lag (the rate features are ~0 in a
//! hold). So the gain model of a goniometer calibration is shrunk toward
//! what the other recipients' gain models did, by a generalised ridge whose
//! per-term precision is the spread across them (`μ`, `τ`: mean and standard
//! deviation over the prior calibrations; `κ`: the noise variance per
//! *independent* observation, [`eb_strength`]):
//!
//! `θ̂ = argmin Σ (y − zᵀPθ)² + κ Σ_i (θ_i − μ_i)² / τ_i²`.
//!
//! What transfers is each *site's* correction of its own sensor: the trunk
//! angle from that sensor alone, `θ ≈ c_k + G_k a_k + X_k b_k + L_k ρ_k`
//! (offset, gain, cross-talk from the other axis, lag: tissue of gain g
//! lagging by τ gives G = 1/g, L = τ/g), fitted by least squares on each
//! prior calibration's own training statistics. The gain model of the new
//! calibration is the eq. (8) average of those corrected angles,
//! `ā = Σ_k w_k (c_k + G_k a_k + X_k b_k + L_k ρ_k)` with its own weights `w`
//! (coefficients `β_k = w_k G_k, γ_k = w_k X_k, ρ_k = w_k L_k`, terms
//! `CrossSensorRate`), and `θ_k = (c_k, G_k, X_k, L_k)` is shrunk toward
//! the site's prior. The prior calibrations' fitted gain models themselves
//! do not transfer: the sensors' angles are nearly collinear and a
//! motion-capture fit combines them with large recipient-specific contrasts
//! (coefficients like +2.9 and −1.1 on two sensors; measured: shrinking
//! each site's coefficient toward the other recipients' mean was worse
//! than eq. 8, ×1.05 on the standard simulator, docs/accuracy.md section
//! 4). [`empirical_prior`] takes only calibrations with exactly this
//! calibration's set of sites (the tissue a site shows is what is shared).

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::consistency::Consistency;
use super::gain::{GainTerms, weighted_coefs};
use super::set::FusionSet;
use super::stats::{GramStats, Layout};
use super::types::{Axis, PerAxis, SensorMask};

/// Fewest prior calibrations with this calibration's sites: the spread of
/// fewer is not an estimate.
pub const MIN_PRIOR_CALIBRATIONS: usize = 3;

/// Floors on a prior's spread, so that a term every prior calibration left
/// at the same value (a term set without it: exactly 0) is not pinned there
/// with infinite precision.
const GAIN_SD_FLOOR: f64 = 0.02;
const RATE_SD_FLOOR_S: f64 = 0.005;
const INTERCEPT_SD_FLOOR_DEG: f64 = 0.25;
/// Floor on the residual variance behind [`eb_strength`], degrees².
const NOISE_FLOOR_DEG2: f64 = 0.1;

/// Mean and standard deviation of one coefficient across calibrations.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Moments {
    pub mean: f64,
    pub sd: f64,
}

impl Moments {
    /// Sample mean and (n − 1) standard deviation, the latter at least
    /// `floor`.
    fn of(values: impl Iterator<Item = f64> + Clone, floor: f64) -> Moments {
        let n = values.clone().count().max(1) as f64;
        let mean = values.clone().sum::<f64>() / n;
        let var = values.map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0).max(1.0);
        Moments {
            mean,
            sd: var.sqrt().max(floor),
        }
    }
}

/// One sensor's correction `θ_k = (c_k, G_k, X_k, L_k)` at its site.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SitePrior {
    /// The offset `c`, degrees.
    pub intercept_deg: Moments,
    /// `G`: the gain on the sensor's own-axis angle (1 = rigid).
    pub gain: Moments,
    /// `X`: the gain on its other-axis angle.
    pub cross: Moments,
    /// `L`, seconds: the coefficient on its own smoothed rate (the lag).
    pub rate_s: Moments,
}

/// Spread of a [`SitePrior::pinned_rigid`] term: small enough that the
/// data cannot move it (coefficients within ~1e-7 of eq. 8's), large enough
/// to keep the ridge system well conditioned.
const PINNED_SD: f64 = 1e-6;

impl SitePrior {
    fn terms(&self) -> [Moments; 4] {
        [self.intercept_deg, self.gain, self.cross, self.rate_s]
    }

    /// One calibration's correction `θ = (c, G, X, L)` as a prior: its
    /// values with the spread floors, as a prior of identical calibrations
    /// gets (one calibration has no spread of its own; docs/accuracy.md
    /// section 6).
    pub(crate) fn from_one(theta: [f64; 4]) -> SitePrior {
        let m = |mean, sd| Moments { mean, sd };
        SitePrior {
            intercept_deg: m(theta[0], INTERCEPT_SD_FLOOR_DEG),
            gain: m(theta[1], GAIN_SD_FLOOR),
            cross: m(theta[2], GAIN_SD_FLOOR),
            rate_s: m(theta[3], RATE_SD_FLOOR_S),
        }
    }

    /// Eq. (8)'s rigid correction `(0, 1, 0, 0)`, pinned: a sensor that
    /// leans on nothing enters the gain model exactly as it enters the
    /// paper's weighted average (`β_k = w_k`, no offset, cross or lag).
    pub(crate) fn pinned_rigid() -> SitePrior {
        let m = |mean| Moments {
            mean,
            sd: PINNED_SD,
        };
        SitePrior {
            intercept_deg: m(0.0),
            gain: m(1.0),
            cross: m(0.0),
            rate_s: m(0.0),
        }
    }
}

/// The prior of one axis' gain model for one calibration's sensors (in its
/// sensor order). Stored in the gain model it shaped, so that refits on
/// fewer sensors shrink the same way.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisPrior {
    /// How many prior calibrations it summarises.
    pub calibrations: usize,
    pub sensor: Vec<SitePrior>,
}

/// One prior calibration: each sensor's body site (in its sensor order)
/// and its fusions (their training statistics and eq. 8 weights; the
/// statistics must hold each sensor's rates, as those of every
/// motion-capture calibration since issue 11's second round do).
#[derive(Clone, Copy, Debug)]
pub struct PriorSource<'a> {
    pub sites: &'a [String],
    pub fusions: &'a FusionSet,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PriorError {
    #[error("sensor {index}: no body site given")]
    EmptySite { index: usize },
    #[error("body site {site:?} is given to two sensors; a prior needs one sensor per site")]
    DuplicateSite { site: String },
    #[error(
        "{found} prior calibrations have exactly the body sites {sites:?}; \
         the prior needs at least {MIN_PRIOR_CALIBRATIONS}"
    )]
    TooFew { sites: Vec<String>, found: usize },
    #[error("prior calibration {index}: {sensors} sensors but {sites} body sites")]
    SiteCount {
        index: usize,
        sensors: usize,
        sites: usize,
    },
    #[error(
        "prior calibration {index}: its training statistics hold no per-sensor rates \
         (calibrated before issue 11's second round, or with a conservative search)"
    )]
    NoSensorRates { index: usize },
    #[error("prior calibration {index}: {reason}")]
    Unusable { index: usize, reason: String },
}

fn check_sites(sites: &[String]) -> Result<(), PriorError> {
    let mut seen = std::collections::BTreeSet::new();
    for (index, s) in sites.iter().enumerate() {
        if s.trim().is_empty() {
            return Err(PriorError::EmptySite { index });
        }
        if !seen.insert(s.as_str()) {
            return Err(PriorError::DuplicateSite { site: s.clone() });
        }
    }
    Ok(())
}

/// The prior for a calibration whose sensors sit at `sites`, from the
/// `sources` with exactly that set of sites (in any sensor order); sources
/// with other sites are ignored. Leave-one-recipient-out evaluation is the
/// caller's: a recipient's own calibrations must not be among `sources`.
pub fn empirical_prior(
    sources: &[PriorSource<'_>],
    sites: &[String],
) -> Result<PerAxis<AxisPrior>, PriorError> {
    check_sites(sites)?;
    let mut wanted: Vec<&str> = sites.iter().map(String::as_str).collect();
    wanted.sort_unstable();
    // Per matching source, per axis, per sensor of ours: its fitted θ_k.
    let mut matched: Vec<PerAxis<Vec<[f64; 4]>>> = Vec::new();
    for (index, src) in sources.iter().enumerate() {
        let f = src.fusions;
        if f.sensors != src.sites.len() {
            return Err(PriorError::SiteCount {
                index,
                sensors: f.sensors,
                sites: src.sites.len(),
            });
        }
        let mut theirs: Vec<&str> = src.sites.iter().map(String::as_str).collect();
        theirs.sort_unstable();
        if theirs != wanted || check_sites(src.sites).is_err() {
            continue;
        }
        let unusable = |reason: String| PriorError::Unusable { index, reason };
        let layout = f.layout().map_err(|e| unusable(e.to_string()))?;
        if !layout.sensor_rates {
            return Err(PriorError::NoSensorRates { index });
        }
        let at: BTreeMap<&str, usize> = src
            .sites
            .iter()
            .enumerate()
            .map(|(k, s)| (s.as_str(), k))
            .collect();
        matched.push(PerAxis::try_from_fn(|axis| {
            sites
                .iter()
                .map(|s| {
                    sensor_fit(&f.stats, layout, axis, at[s.as_str()]).ok_or_else(|| {
                        unusable(format!("the single-sensor fit at {s:?} is singular"))
                    })
                })
                .collect::<Result<Vec<_>, _>>()
        })?);
    }
    if matched.len() < MIN_PRIOR_CALIBRATIONS {
        return Err(PriorError::TooFew {
            sites: sites.to_vec(),
            found: matched.len(),
        });
    }
    Ok(PerAxis::from_fn(|axis| {
        let of = |k: usize, i: usize, floor: f64| {
            Moments::of(matched.iter().map(|t| t.get(axis)[k][i]), floor)
        };
        AxisPrior {
            calibrations: matched.len(),
            sensor: (0..sites.len())
                .map(|k| SitePrior {
                    intercept_deg: of(k, 0, INTERCEPT_SD_FLOOR_DEG),
                    gain: of(k, 1, GAIN_SD_FLOOR),
                    cross: of(k, 2, GAIN_SD_FLOOR),
                    rate_s: of(k, 3, RATE_SD_FLOOR_S),
                })
                .collect(),
        }
    }))
}

impl AxisPrior {
    /// How many sensors the prior is for.
    pub fn sensors(&self) -> usize {
        self.sensor.len()
    }

    /// Why this prior cannot shape a gain model of `n` sensors, if it
    /// cannot: one site prior per sensor, finite means, positive finite
    /// spreads.
    pub fn check(&self, n: usize) -> Result<(), String> {
        if self.sensors() != n {
            return Err(format!(
                "the prior is for {} sensors, the calibration has {n}",
                self.sensors()
            ));
        }
        let ok = self
            .sensor
            .iter()
            .flat_map(|s| s.terms())
            .all(|m| m.mean.is_finite() && m.sd.is_finite() && m.sd > 0.0);
        if ok {
            Ok(())
        } else {
            Err("every prior mean must be finite and every spread positive".into())
        }
    }
}

/// The empirical-Bayes strength κ of the prior on `stats`: the residual
/// variance per row (of the fitted eq. 8 weights, `weighted_mse`) times
/// rows per independent observation. Rows of one hold or trial are far from
/// independent (100 Hz of one posture), so the data count as `groups`
/// observations, not `rows`: with Gaussian noise of that variance and the
/// prior `θ ~ N(μ, diag τ²)`, the posterior mean is the ridge above.
pub(super) fn eb_strength(weighted_mse: f64, rows: usize, groups: usize) -> f64 {
    weighted_mse.max(NOISE_FLOOR_DEG2) * rows as f64 / groups.max(1) as f64
}

/// The map `P` from the per-sensor corrections `θ = (θ_a)_a`, `θ_a = (c_a,
/// G_a, X_a, L_a)` for the sensors of a mask (in mask order), to the
/// coefficients over `GainTerms::CrossSensorRate.indices(..)`, for their
/// eq. (8) weights `w`.
fn site_map(w: &DVector<f64>) -> DMatrix<f64> {
    let m = w.len();
    let mut p = DMatrix::zeros(1 + 3 * m, 4 * m);
    for (a, &wa) in w.iter().enumerate() {
        p[(0, 4 * a)] = wa;
        for block in 0..3 {
            p[(1 + block * m + a, 4 * a + 1 + block)] = wa;
        }
    }
    p
}

/// Every sensor's correction `θ_k = (c, G, X, L)` per axis (in the
/// calibration's sensor order), fitted on `fusions`' own training
/// statistics as [`empirical_prior`] fits a source's.
pub(crate) fn corrections(fusions: &FusionSet) -> Result<PerAxis<Vec<[f64; 4]>>, PriorError> {
    let unusable = |reason: String| PriorError::Unusable { index: 0, reason };
    let layout = fusions.layout().map_err(|e| unusable(e.to_string()))?;
    if !layout.sensor_rates {
        return Err(PriorError::NoSensorRates { index: 0 });
    }
    PerAxis::try_from_fn(|axis| {
        (0..fusions.sensors)
            .map(|k| {
                sensor_fit(&fusions.stats, layout, axis, k).ok_or_else(|| {
                    unusable(format!("the single-sensor fit of sensor {k} is singular"))
                })
            })
            .collect()
    })
}

/// Sensor `k`'s correction `θ_k = (c, G, X, L)` by least squares on
/// `stats` (the trunk angle from that sensor alone); a vanishing ridge
/// toward the rigid `(0, 1, 0, 0)` only keeps a term the data never excite
/// determined.
fn sensor_fit(stats: &GramStats, layout: Layout, axis: Axis, k: usize) -> Option<[f64; 4]> {
    let idx = [
        0,
        layout.angle(axis, k),
        layout.angle(axis.other(), k),
        layout.sensor_rate(axis, k),
    ];
    let mut a = stats.sub_matrix(&idx);
    let mut rhs = stats.sub_vector(axis, &idx);
    let rigid = [0.0, 1.0, 0.0, 0.0];
    for (i, v) in rigid.iter().enumerate() {
        let d = 1e-9 * a[(i, i)].max(stats.rows as f64);
        a[(i, i)] += d;
        rhs[i] += d * v;
    }
    let t = a.cholesky()?.solve(&rhs);
    t.iter()
        .all(|v| v.is_finite())
        .then(|| [t[0], t[1], t[2], t[3]])
}

/// The gain model shrunk toward the prior around the eq. (8) weights `w`
/// of the sensors of `mask`: coefficients over
/// `GainTerms::CrossSensorRate.indices(layout, axis, mask)`; `None` when
/// the statistics lack per-sensor rates, the prior is unusable or the
/// system is singular. `consistency`: the unreferenced rows' term and its
/// weight `λ_c` (docs/accuracy.md section 13), added to the same system.
#[allow(clippy::too_many_arguments)]
pub(super) fn fit_toward_prior(
    stats: &GramStats,
    layout: Layout,
    axis: Axis,
    mask: SensorMask,
    prior: &AxisPrior,
    w: &DVector<f64>,
    kappa: f64,
    consistency: Option<(&Consistency, f64)>,
) -> Option<DVector<f64>> {
    let idx = GainTerms::CrossSensorRate.indices(layout, axis, mask);
    let usable = layout.sensor_rates
        && prior.check(layout.n).is_ok()
        && kappa > 0.0
        && kappa.is_finite()
        && idx.len() == 1 + 3 * w.len();
    if !usable {
        return None;
    }
    let p = site_map(w);
    let mut a = p.transpose() * stats.sub_matrix(&idx) * &p;
    let mut rhs = p.transpose() * stats.sub_vector(axis, &idx);
    let present = mask.indices().filter(|&k| k < layout.n);
    for (j, k) in present.enumerate() {
        for (i, m) in prior.sensor[k].terms().iter().enumerate() {
            let d = kappa / (m.sd * m.sd);
            a[(4 * j + i, 4 * j + i)] += d;
            rhs[4 * j + i] += d * m.mean;
        }
    }
    if let Some((c, lambda)) = consistency {
        if !(lambda.is_finite() && lambda >= 0.0) || c.stats.dim != stats.dim {
            return None;
        }
        let form = c.form(layout, axis, mask, w);
        let mu = DVector::from_iterator(
            4 * w.len(),
            mask.indices()
                .filter(|&k| k < layout.n)
                .flat_map(|k| prior.sensor[k].terms().map(|m| m.mean)),
        );
        let base = GainTerms::Offset.indices(layout, axis, mask);
        let hold_mse = stats.sse(axis, &base, &weighted_coefs(w)) / stats.rows.max(1) as f64;
        a += &form * (lambda * c.noise_factor(hold_mse, &form, &mu));
    }
    let theta = a.cholesky()?.solve(&rhs);
    Some(p * theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(s: &[&str]) -> Vec<String> {
        s.iter().map(|s| s.to_string()).collect()
    }

    /// A motion-capture-like training set: three sensors whose tissue
    /// tilts `gain` times the trunk and lags it by `lag_s`, five trials of
    /// broadband motion, fitted with the default search.
    fn lagging(gain: f64, lag_s: f64, seed: u64) -> FusionSet {
        use crate::fusion::types::MAX_SENSORS;
        use crate::fusion::{FoldBy, FusionTrainingSet, ModelSearch, StreamState};
        use crate::units::TrunkAngles;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut set = FusionTrainingSet::new(3, true).unwrap();
        for g in 0..5u32 {
            let mut state = StreamState::default();
            let ph = g as f64 + seed as f64;
            let th = |t: f64| 20.0 * (0.7 * t + ph).sin() + 10.0 * (1.9 * t + 2.0 * ph).sin();
            for i in 0..2000 {
                let t = i as f64 * 0.01;
                let mut angles = [[0.0; 2]; MAX_SENSORS];
                for a in angles.iter_mut().take(3) {
                    let e: f64 = rng.random_range(-0.2..0.2);
                    *a = [
                        gain * th(t - lag_s) + e,
                        0.5 * gain * th(t - lag_s - 5.0) + e,
                    ];
                }
                let rate = state.update(t, SensorMask(7), &angles);
                let own = state.sensor_rates(SensorMask(7));
                set.push(
                    g,
                    &angles,
                    rate,
                    &own,
                    TrunkAngles::new(th(t), 0.5 * th(t - 5.0)),
                );
            }
        }
        crate::fusion::fit_fusions_scored(&set, FoldBy::Trial, ModelSearch::CvMinimum, None, None)
            .unwrap()
            .0
    }

    /// Tissue of gain g lagging by τ reads `a ≈ g(θ − τθ̇)`, so the trunk is
    /// `θ ≈ a/g + (τ/g) ρ`: each prior calibration's single-sensor
    /// corrections recover G ≈ 1/g and L ≈ τ/g, and the prior is their mean
    /// and spread, from the calibrations with the same sites only.
    #[test]
    fn the_prior_recovers_a_known_gain_and_lag_from_calibrations_with_the_same_sites() {
        let a = names(&["chest", "belly", "back"]);
        // The same sites in another sensor order count.
        let b = names(&["back", "chest", "belly"]);
        let other = names(&["chest", "belly", "hip"]);
        let (tau, gains) = (0.15, [0.8, 0.85, 0.9]);
        let fits: Vec<FusionSet> = gains
            .iter()
            .enumerate()
            .map(|(i, &g)| lagging(g, tau, i as u64))
            .collect();
        let odd = lagging(0.5, 0.5, 9);
        let sources = [
            PriorSource {
                sites: &a,
                fusions: &fits[0],
            },
            PriorSource {
                sites: &b,
                fusions: &fits[1],
            },
            PriorSource {
                sites: &a,
                fusions: &fits[2],
            },
            PriorSource {
                sites: &other,
                fusions: &odd,
            },
        ];
        let p = empirical_prior(&sources, &a).unwrap();
        assert_eq!(p.pitch.calibrations, 3);
        let g_mean = gains.iter().map(|g| 1.0 / g).sum::<f64>() / 3.0;
        let l_mean = gains.iter().map(|g| tau / g).sum::<f64>() / 3.0;
        for s in p.pitch.sensor.iter().chain(&p.roll.sensor) {
            // The least-squares fit with a 0.1 s smoothed rate is not the
            // first-order Taylor model exactly: within 12 % (measured 7 %
            // and 10 % here).
            assert!(
                (s.gain.mean - g_mean).abs() < 0.12 * g_mean,
                "{s:?} vs G {g_mean}"
            );
            assert!(
                (s.rate_s.mean - l_mean).abs() < 0.12 * l_mean,
                "{s:?} vs L {l_mean}"
            );
            assert!(s.gain.sd > 0.03 && s.gain.sd < 0.1, "{s:?}");
            assert!(s.intercept_deg.mean.abs() < 0.2, "{s:?}");
            assert!(s.cross.mean.abs() < 0.1, "{s:?}");
        }
    }

    /// Five static holds of two sensors (gains 0.8 and 0.9, rates 0).
    fn holds(seed: u64) -> crate::fusion::FusionTrainingSet {
        use crate::fusion::types::MAX_SENSORS;
        use crate::units::TrunkAngles;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut set = crate::fusion::FusionTrainingSet::new(2, true).unwrap();
        let poses = [
            (0.0, 0.0),
            (30.0, 0.0),
            (-20.0, 0.0),
            (0.0, 25.0),
            (0.0, -25.0),
        ];
        for (g, &(p, r)) in poses.iter().enumerate() {
            for _ in 0..200 {
                let mut angles = [[0.0; 2]; MAX_SENSORS];
                for (k, gain) in [0.8, 0.9].into_iter().enumerate() {
                    angles[k] = [
                        gain * p + rng.random_range(-0.3..0.3),
                        gain * r + rng.random_range(-0.3..0.3),
                    ];
                }
                set.push(
                    g as u32,
                    &angles,
                    [0.0; 2],
                    &[[0.0; 2]; MAX_SENSORS],
                    TrunkAngles::new(p, r),
                );
            }
        }
        set
    }

    proptest::proptest! {
        /// What the holds cannot see (the rate: 0 in a hold) stays exactly
        /// at the prior's mean whatever the strength, spread over the
        /// sensors by their weights; an infinite strength gives the prior's
        /// model; a vanishing one the data's (the gain that undoes 0.8–0.9).
        #[test]
        fn unseen_terms_keep_the_prior_and_strength_interpolates(
            means in proptest::array::uniform4(-2.0f64..2.0),
            log_kappa in -2.0f64..6.0,
            w0 in 0.0f64..1.0,
            seed in 0u64..1000,
        ) {
            let set = holds(seed);
            let total = set.total();
            let m = |mean| Moments { mean, sd: 0.1 };
            let site = SitePrior {
                intercept_deg: m(means[0]),
                gain: m(means[1]),
                cross: m(means[2]),
                rate_s: m(means[3]),
            };
            let prior = AxisPrior {
                calibrations: 3,
                sensor: vec![site; 2],
            };
            let full = SensorMask::all(2);
            let w = DVector::from_vec(vec![w0, 1.0 - w0]);
            for axis in Axis::BOTH {
                let fit = |kappa: f64| {
                    fit_toward_prior(&total, set.layout, axis, full, &prior, &w, kappa, None).unwrap()
                };
                // [c, a_1, a_2, b_1, b_2, ρ_1, ρ_2]
                let beta = fit(10f64.powf(log_kappa));
                for k in 0..2 {
                    proptest::prop_assert!((beta[5 + k] - w[k] * means[3]).abs() < 1e-9, "{beta}");
                }
                let strong = fit(1e18);
                let theta = DVector::from_iterator(8, means.into_iter().chain(means));
                let mu = site_map(&w) * theta;
                for (b, m) in strong.iter().zip(mu.iter()) {
                    proptest::prop_assert!((b - m).abs() < 1e-6, "{strong} vs {mu}");
                }
                let weak = fit(1e-6);
                let gain = 0.8 * weak[1] + 0.9 * weak[2];
                proptest::prop_assert!((gain - 1.0).abs() < 0.01, "{weak}");
            }
        }
    }

    #[test]
    fn too_few_or_ambiguous_sites_are_clear_errors() {
        let f = lagging(0.9, 0.1, 1);
        let three = names(&["chest", "belly", "back"]);
        let sources = [PriorSource {
            sites: &three,
            fusions: &f,
        }; 2];
        let e = empirical_prior(&sources, &three).unwrap_err();
        assert_eq!(
            e,
            PriorError::TooFew {
                sites: three.clone(),
                found: 2
            }
        );
        assert!(e.to_string().contains("at least 3"), "{e}");
        let e = empirical_prior(&sources, &names(&["chest", "chest"])).unwrap_err();
        assert!(matches!(e, PriorError::DuplicateSite { .. }), "{e}");
        let two = names(&["chest", "belly"]);
        let bad = [PriorSource {
            sites: &two,
            fusions: &f,
        }];
        let e = empirical_prior(&bad, &two).unwrap_err();
        assert!(matches!(e, PriorError::SiteCount { index: 0, .. }), "{e}");
        // Statistics without per-sensor rates cannot give a lag.
        let old = crate::fusion::cross_validation::fit_fusions(
            &crate::fusion::test_support::synthetic(3, &[0.8, 0.9, 1.0], 5, 1),
            crate::fusion::FoldBy::Trial,
        )
        .unwrap();
        let olds = [PriorSource {
            sites: &three,
            fusions: &old,
        }];
        let e = empirical_prior(&olds, &three).unwrap_err();
        assert_eq!(e, PriorError::NoSensorRates { index: 0 });
    }
}
