//! The fitted fusions of a calibration ([`FusionSet`], part of the stored
//! document) and their refits when sensors are excluded.

use std::collections::BTreeMap;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use super::consistency::Consistency;
use super::gain::{GainAxis, gain_axis_for};
use super::model_search::ModelSearch;
use super::prefilter::PreFilter;
use super::simplex::fit_weights;
use super::stats::{GramStats, Layout};
use super::townsend::townsend_sigma_for;
use super::types::{Axis, FusionError, FusionKind, PerAxis, SensorMask};

/// Cross-validated RMSE per axis, degrees.
pub type CvError = PerAxis<f64>;

/// How the cross-validation folds were formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FoldBy {
    Trial,
    Hold,
    /// Contiguous blocks of trials with a gap ([`super::ModelSearch::CvMinimumBlocks`]).
    Block,
    /// The trials' holds and transitions with a gap
    /// ([`super::ModelSearch::CvMinimumSegments`]).
    Segment,
}

/// All fitted fusions of a calibration, with their cross-validated errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusionSet {
    pub sensors: usize,
    /// Eq. (8) weights on the full sensor set, normalised (Σ = 1).
    pub weighted: PerAxis<Vec<f64>>,
    /// Eq. (9) σ on the full sensor set.
    pub townsend: PerAxis<Vec<f64>>,
    /// The gain-corrected model; absent when there were too few groups to
    /// cross-validate it.
    pub gain: Option<PerAxis<GainAxis>>,
    /// Leave-one-group-out RMSE of each model (absent without CV).
    pub cv_rmse_deg: BTreeMap<FusionKind, CvError>,
    pub cv_folds: usize,
    pub fold_by: FoldBy,
    /// The model run-time fusion uses unless asked otherwise.
    pub default: FusionKind,
    /// Training statistics over all rows: lets any sensor subset be refitted.
    pub stats: GramStats,
    /// Sensors taken out of the fusion after training (a module that moved):
    /// their readings are ignored and every model is the optimal one on the
    /// remaining sensors, refitted on `stats`. Absent (0) in ordinary
    /// documents.
    #[serde(default, skip_serializing_if = "mask_is_empty")]
    pub excluded: SensorMask,
    /// The low-pass applied to every reading before rotation, chosen by
    /// cross-validation; absent: none (and in documents written before it
    /// existed, which therefore fuse exactly as they always did).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prefilter: Option<PreFilter>,
    /// The cross-validation behind that choice: one entry per candidate
    /// ("no filter" first). Empty when no choice was made.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub prefilter_cv: Vec<PreFilterScore>,
    /// How the gain model was chosen (absent: the conservative search of
    /// documents written before issue 11's second round).
    #[serde(default, skip_serializing_if = "is_conservative")]
    pub model_search: ModelSearch,
    /// Nested leave-one-group-out RMSE of the gain model's whole selection
    /// (terms and penalty chosen again inside each outer fold): compared
    /// with `cv_rmse_deg.gain`, what the choice itself costs. Absent with
    /// fewer than three groups and in older documents.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nested_cv_rmse_deg: Option<CvError>,
    /// A goniometer session's unreferenced rows whose sensors' agreement
    /// the prior's gain model also weighed (docs/accuracy.md section 13),
    /// kept so refits on fewer sensors weigh it alike. Absent unless asked
    /// for (and in every document written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub consistency: Option<Consistency>,
}

fn is_conservative(s: &ModelSearch) -> bool {
    *s == ModelSearch::Conservative
}

/// One pre-filter candidate's leave-one-group-out errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PreFilterScore {
    /// `None`: no filter.
    pub cutoff_hz: Option<f64>,
    /// The weighted model's (eq. 8) CV RMSE with this filter.
    pub weighted: CvError,
    /// The CV RMSE of the model the calibration would default to with it.
    pub default: CvError,
    pub default_kind: FusionKind,
}

fn mask_is_empty(m: &SensorMask) -> bool {
    m.is_empty()
}

impl FusionSet {
    /// The feature layout of the stored statistics.
    pub(super) fn layout(&self) -> Result<Layout, FusionError> {
        let st = &self.stats;
        let d = st.dim;
        let sized = st.xtx.len() == d * d && st.xty.pitch.len() == d && st.xty.roll.len() == d;
        Layout::of(self.sensors, d)
            .filter(|_| sized)
            .ok_or_else(|| {
                FusionError::Inconsistent(format!(
                    "training statistics of dimension {} do not fit {} sensors",
                    self.stats.dim, self.sensors
                ))
            })
    }

    /// The sensors the fusion may use: all but the excluded ones.
    pub(crate) fn active(&self) -> SensorMask {
        SensorMask(SensorMask::all(self.sensors).0 & !self.excluded.0)
    }

    /// The same fusion with `drop` excluded as well: every model refitted on
    /// the remaining sensors from the training statistics (the optimal subset
    /// solution, not renormalised weights). Cross-validated errors describe
    /// the full set and are removed; the default model is kept.
    pub(crate) fn without(&self, drop: SensorMask) -> Result<FusionSet, FusionError> {
        self.with_excluded(SensorMask(self.excluded.0 | drop.0))
    }

    /// The same fusion with exactly `excluded` left out (an excluded sensor
    /// can come back): every model refitted from the training statistics,
    /// which hold every sensor, as [`Self::without`] does.
    pub(crate) fn with_excluded(&self, excluded: SensorMask) -> Result<FusionSet, FusionError> {
        let n = self.sensors;
        let mut out = self.clone();
        out.excluded = SensorMask(excluded.0 & SensorMask::all(n).0);
        let active = out.active();
        if active.is_empty() {
            return Err(FusionError::Inconsistent(
                "every sensor would be excluded".into(),
            ));
        }
        let layout = self.layout()?;
        let present: Vec<usize> = active.indices().collect();
        let mut weighted = PerAxis::<Vec<f64>>::default();
        let mut gain = PerAxis::<Option<GainAxis>>::default();
        for axis in Axis::BOTH {
            let w = fit_weights(&self.stats, layout, axis, active)?;
            let mut full = vec![0.0; n];
            for (a, &k) in present.iter().enumerate() {
                full[k] = w[a];
            }
            if let Some(fitted) = self.refit_gain(axis, active, &w)? {
                match axis {
                    Axis::Pitch => gain.pitch = Some(fitted),
                    Axis::Roll => gain.roll = Some(fitted),
                }
            }
            match axis {
                Axis::Pitch => weighted.pitch = full,
                Axis::Roll => weighted.roll = full,
            }
        }
        out.townsend = PerAxis {
            pitch: townsend_sigma_for(&weighted.pitch),
            roll: townsend_sigma_for(&weighted.roll),
        };
        out.weighted = weighted;
        out.gain = match (gain.pitch, gain.roll) {
            (Some(pitch), Some(roll)) => Some(PerAxis { pitch, roll }),
            _ => None,
        };
        out.cv_rmse_deg.clear();
        Ok(out)
    }

    /// The gain model, with its terms and penalty, refitted on the sensors
    /// of `mask` around their eq. (8) weights `w`; `None` without one.
    pub(super) fn refit_gain(
        &self,
        axis: Axis,
        mask: SensorMask,
        w: &DVector<f64>,
    ) -> Result<Option<GainAxis>, FusionError> {
        let Some(g) = &self.gain else {
            return Ok(None);
        };
        let ga = g.get(axis);
        gain_axis_for(
            &self.stats,
            self.layout()?,
            axis,
            mask,
            ga.terms,
            ga.lambda,
            ga.rate_lambda,
            w,
            ga.prior.as_ref(),
            self.consistency
                .as_ref()
                .map(|c| (c, c.weight(self.stats.rows, self.cv_folds))),
        )
        .map(Some)
        .ok_or_else(|| FusionError::Inconsistent("gain subset is singular".into()))
    }
}
