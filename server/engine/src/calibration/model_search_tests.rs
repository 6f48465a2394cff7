//! The model search in whole calibrations (issue 11, round 2): the default
//! of each method, and per-sensor rate terms applied identically offline and
//! in a stream.

use super::*;
use crate::fusion::{FusionKind, GainTerms, ModelSearch, StreamState};
use crate::session::TrialSet;
use crate::simulate::{SimConfig, simulate};

/// A motion-capture calibration searches with the plain CV minimum and
/// per-sensor rates by default, reports the nested CV of that choice, and
/// a fuser compiled from its JSON document, its stream state carried from
/// batch to batch, gives the offline fuser's estimates bit for bit.
#[test]
fn per_sensor_rate_terms_fuse_the_same_offline_and_streamed() {
    let sim = simulate(&SimConfig {
        seed: 3,
        sensors: 4,
        ..SimConfig::default()
    })
    .unwrap();
    let cal = calibrate(
        &sim.mocap,
        &CalibrationOptions {
            trials: Some(TrialSet::parse("0-4").unwrap()),
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    let f = &cal.fusions;
    assert_eq!(f.model_search, ModelSearch::CvMinimum);
    assert_eq!(f.stats.dim, 4 * 4 + 3);
    assert!(f.nested_cv_rmse_deg.is_some());
    let gain = f.gain.as_ref().unwrap();
    assert!(
        [&gain.pitch, &gain.roll].iter().any(|g| matches!(
            g.terms,
            GainTerms::SensorRate | GainTerms::CrossSensorRate
        ) && g.sensor_rate_s.iter().any(|&c| c != 0.0)),
        "{gain:?}"
    );
    let back: Calibration = serde_json::from_str(&serde_json::to_string(&cal).unwrap()).unwrap();
    assert_eq!(back, cal);
    let (offline, streamed) = (cal.fuser().unwrap(), back.fuser().unwrap());
    let mut a = StreamState::default();
    let mut b = StreamState::default();
    let s = &sim.mocap;
    let mut differs_from_weighted = false;
    for batch in (0..s.len()).collect::<Vec<_>>().chunks(41) {
        let mut carried = b.clone();
        for &i in batch {
            let x = offline.fuse(s.t(i), s.frame_readings(i), &mut a);
            let y = streamed.fuse(s.t(i), s.frame_readings(i), &mut carried);
            assert_eq!(x, y, "frame {i}");
            differs_from_weighted |=
                x.estimate(FusionKind::Gain) != x.estimate(FusionKind::Weighted);
        }
        b = carried;
    }
    assert!(differs_from_weighted);
}

/// A goniometer calibration fits and reports the gain model but defaults
/// to the weighted average: its holds cannot show which gain terms
/// generalise (docs/accuracy.md, section 4).
#[test]
fn a_goniometer_calibration_defaults_to_the_weighted_model() {
    let sim = simulate(&SimConfig {
        seed: 18,
        ..SimConfig::default()
    })
    .unwrap();
    let cal = calibrate(
        &sim.goniometer,
        &CalibrationOptions {
            method: Method::Goniometer,
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    assert_eq!(cal.fusions.model_search, ModelSearch::WeightedDefault);
    assert_eq!(cal.fusions.default, FusionKind::Weighted);
    assert!(cal.fusions.gain.is_some());
    assert_eq!(cal.fusions.stats.dim, 2 * 6 + 3);
}
