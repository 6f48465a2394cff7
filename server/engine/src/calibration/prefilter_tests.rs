//! The pre-filter in whole calibrations (issue 11): chosen by
//! cross-validation only where it helps, applied identically at training and
//! run time, and invisible to documents written before it existed.

use nalgebra::Vector3;

use super::test_support::assert_streamed_equals_offline;
use super::*;
use crate::fusion::{FusionKind, ModelSearch, PreFilter};
use crate::session::{RawFrame, Session, TrialSet};
use crate::simulate::{SimConfig, TissueVariant, simulate};

fn trials(s: &str) -> Option<TrialSet> {
    Some(TrialSet::parse(s).unwrap())
}

/// A `trunkcal.calibration.v1` document written by the engine before the
/// pre-filter existed (`local fit` on `local simulate --seed 2 --sensors 3`,
/// trials 0-4) still loads, has no filter, and scores exactly what that
/// engine's `local evaluate --json` printed on trials 5-9, bit for bit; a
/// fresh calibration with the search off and the conservative model search
/// (the engine of that time) is the same document's fusion.
#[test]
fn a_document_from_before_the_prefilter_fuses_bit_identically() {
    let doc: Calibration =
        serde_json::from_str(include_str!("testdata/v1_before_prefilter.json")).unwrap();
    assert_eq!(doc.fusions.prefilter, None);
    let expected: Evaluation =
        serde_json::from_str(include_str!("testdata/v1_before_prefilter.eval.json")).unwrap();
    let sim = simulate(&SimConfig {
        seed: 2,
        sensors: 3,
        ..SimConfig::default()
    })
    .unwrap();
    let got = evaluate(&doc, &sim.mocap, trials("5-9").as_ref()).unwrap();
    assert_eq!(got, expected);
    let fresh = calibrate(
        &sim.mocap,
        &CalibrationOptions {
            trials: trials("0-4"),
            prefilter: PreFilterSearch::Off,
            model_search: Some(ModelSearch::Conservative),
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    assert_eq!(fresh.fusions, doc.fusions);
}

/// With a filter on: the statistics the fusion was trained on are those of
/// the run-time path (the weighted model's training error from the stored
/// statistics equals its error fused frame by frame), and a stream fused
/// by a fuser compiled from the JSON document, its state carried over from
/// batch to batch, gives the offline fuser's estimates bit for bit.
#[test]
fn with_a_prefilter_training_offline_and_streamed_fusion_agree() {
    let mut cfg = SimConfig {
        seed: 4,
        sensors: 4,
        mocap_trials: 4,
        ..SimConfig::default()
    };
    cfg.realism.variant = TissueVariant::Propulsion;
    let sim = simulate(&cfg).unwrap();
    let cal = calibrate(
        &sim.mocap,
        &CalibrationOptions {
            trials: trials("0-1"),
            prefilter: PreFilterSearch::Fixed { cutoff_hz: 2.0 },
            ..CalibrationOptions::default()
        },
    )
    .unwrap();
    assert_eq!(cal.fusions.prefilter, Some(PreFilter { cutoff_hz: 2.0 }));

    // Training statistics vs the run-time path, weighted pitch (eq. 8).
    let st = &cal.fusions.stats;
    let mut beta = vec![0.0; st.dim];
    for (k, w) in cal.fusions.weighted.pitch.iter().enumerate() {
        beta[1 + k] = *w;
    }
    let quad: f64 = (0..st.dim)
        .flat_map(|i| (0..st.dim).map(move |j| (i, j)))
        .map(|(i, j)| beta[i] * beta[j] * st.xtx[i * st.dim + j])
        .sum();
    let cross: f64 = beta.iter().zip(&st.xty.pitch).map(|(b, c)| b * c).sum();
    let sse = st.yty.pitch - 2.0 * cross + quad;
    let m = &cal.training_metrics;
    assert_eq!(m.samples, st.rows);
    let run_time = m.fusion[&FusionKind::Weighted].pitch.rmse_deg;
    assert!(
        ((sse / st.rows as f64).sqrt() - run_time).abs() < 1e-9,
        "{} vs {run_time}",
        (sse / st.rows as f64).sqrt()
    );

    assert_streamed_equals_offline(&cal, &sim.mocap, 37);
}

/// Readings with a 12 Hz vibration (0.15 g) on rigid, noise-free sensors:
/// cross-validation picks a low-pass below it, and it beats no filter on the test
/// trials. Without the vibration it picks no filter (its lag only hurts).
#[test]
fn cross_validation_picks_a_filter_for_vibration_and_none_without() {
    let mut cfg = SimConfig::ideal(6);
    cfg.sensors = 3;
    cfg.mocap_trials = 6;
    let sim = simulate(&cfg).unwrap();
    let shake = |s: &Session| {
        let frames = (0..s.len())
            .map(|i| {
                let t = s.t(i);
                let v = 0.15 * (std::f64::consts::TAU * 12.0 * t).sin();
                RawFrame {
                    t,
                    trial: s.trial(i),
                    label: s.label(i),
                    ref_pitch: s.ref_pitch(i),
                    ref_roll: s.ref_roll(i),
                    readings: s
                        .frame_readings(i)
                        .iter()
                        .map(|a| a + Vector3::new(v, -0.5 * v, 0.3 * v))
                        .collect(),
                }
            })
            .collect();
        Session::new(s.sensors().to_vec(), frames).unwrap()
    };
    let opts = |prefilter| CalibrationOptions {
        trials: trials("0-2"),
        prefilter,
        ..CalibrationOptions::default()
    };
    let shaken = shake(&sim.mocap);
    let auto = calibrate(&shaken, &opts(PreFilterSearch::CrossValidated)).unwrap();
    let cutoff = auto.fusions.prefilter.expect("a filter for the vibration");
    assert!(cutoff.cutoff_hz < 12.0, "{cutoff:?}");
    assert_eq!(auto.fusions.prefilter_cv.len(), 5);
    assert_eq!(auto.fusions.prefilter_cv[0].cutoff_hz, None);
    let off = calibrate(&shaken, &opts(PreFilterSearch::Off)).unwrap();
    let test = |c: &Calibration| {
        let e = evaluate(c, &shaken, trials("3-5").as_ref()).unwrap();
        let m = &e.fusion[&FusionKind::Weighted];
        m.pitch.rmse_deg + m.roll.rmse_deg
    };
    assert!(
        test(&auto) < 0.5 * test(&off),
        "{} vs {}",
        test(&auto),
        test(&off)
    );

    let calm = calibrate(&sim.mocap, &opts(PreFilterSearch::CrossValidated)).unwrap();
    assert_eq!(
        calm.fusions.prefilter, None,
        "{:?}",
        calm.fusions.prefilter_cv
    );
}
