//! A goniometer calibration with an empirical-Bayes prior from other
//! recipients' motion-capture calibrations (issue 11, docs/accuracy.md
//! section 4): the prior's model is the default, it is stored with the
//! document, refits on fewer sensors keep it, and run-time fusion applies
//! it identically offline and streamed.

use super::*;
use crate::fusion::{
    AxisPrior, ConsistencyMean, ConsistencyRows, ConsistencyWeight, FusionKind, FusionSet,
    GainTerms, ModelSearch, PerAxis, PriorSource, SensorMask, empirical_prior,
};
use crate::session::Session;
use crate::session::TrialSet;
use crate::simulate::{SimConfig, SimulatedRecipient, simulate};

fn recipient(seed: u64) -> SimulatedRecipient {
    simulate(&SimConfig {
        seed,
        sensors: 4,
        ..SimConfig::default()
    })
    .unwrap()
}

fn sites(r: &SimulatedRecipient) -> Vec<String> {
    r.truth
        .sensors
        .iter()
        .map(|s| format!("{:?}", s.site))
        .collect()
}

fn mocap_fusions(r: &SimulatedRecipient) -> FusionSet {
    calibrate(
        &r.mocap,
        &CalibrationOptions {
            trials: Some(TrialSet::parse("0-4").unwrap()),
            ..CalibrationOptions::default()
        },
    )
    .unwrap()
    .fusions
}

/// Recipient `seed` and the prior from recipients 11–13's mocap
/// calibrations.
fn new_recipient_and_prior(seed: u64) -> (SimulatedRecipient, PerAxis<AxisPrior>) {
    let others: Vec<(Vec<String>, FusionSet)> = (11..14)
        .map(recipient)
        .map(|r| (sites(&r), mocap_fusions(&r)))
        .collect();
    let sources: Vec<PriorSource<'_>> = others
        .iter()
        .map(|(s, f)| PriorSource {
            sites: s,
            fusions: f,
        })
        .collect();
    let new = recipient(seed);
    let prior = empirical_prior(&sources, &sites(&new)).unwrap();
    (new, prior)
}

#[test]
fn a_goniometer_calibration_with_a_prior_defaults_to_the_prior_model() {
    let (new, prior) = new_recipient_and_prior(20);
    let gonio = |search: Option<ModelSearch>, gain_prior| {
        calibrate(
            &new.goniometer,
            &CalibrationOptions {
                method: Method::Goniometer,
                model_search: search,
                gain_prior,
                ..CalibrationOptions::default()
            },
        )
    };
    let cal = gonio(None, Some(prior.clone())).unwrap();
    let f = &cal.fusions;
    assert_eq!(f.model_search, ModelSearch::EmpiricalPrior);
    assert_eq!(f.default, FusionKind::Gain);
    assert!(f.cv_rmse_deg.contains_key(&FusionKind::Gain));
    let gain = f.gain.as_ref().unwrap();
    for (g, p, w) in [
        (&gain.pitch, &prior.pitch, &f.weighted.pitch),
        (&gain.roll, &prior.roll, &f.weighted.roll),
    ] {
        assert_eq!(g.terms, GainTerms::CrossSensorRate);
        assert_eq!(g.prior.as_ref(), Some(p));
        assert!(g.lambda.is_some_and(|k| k > 0.0), "{g:?}");
        // Holds barely move (sway only): each sensor's lag term stays
        // within a prior spread of its site's (times its weight).
        for ((c, wk), site) in g.sensor_rate_s.iter().zip(w).zip(&p.sensor) {
            assert!(
                (c - wk * site.rate_s.mean).abs() <= wk * site.rate_s.sd,
                "{g:?}"
            );
        }
    }
    assert!(
        gain.pitch.sensor_rate_s.iter().any(|&c| c != 0.0),
        "{gain:?}"
    );

    // The document round-trips, and streamed fusion is the offline one.
    assert!(check_streamed_equals_offline(&cal, &new));

    // A sensor left out: the gain model is refitted toward the same prior.
    let fewer = f.without(SensorMask(1)).unwrap();
    let g = fewer.gain.as_ref().unwrap();
    assert_eq!(g.pitch.prior.as_ref(), Some(&prior.pitch));
    assert_eq!(g.pitch.sensor[0], 0.0);
    assert_eq!(g.pitch.sensor_rate_s[0], 0.0);
    assert!(g.pitch.sensor[1..].iter().all(|c| c.is_finite()));

    // The CV-gated search keeps the weighted model unless the holds agree.
    let gated = gonio(Some(ModelSearch::EmpiricalPriorCv), Some(prior.clone())).unwrap();
    assert_eq!(gated.fusions.model_search, ModelSearch::EmpiricalPriorCv);
    let cv = &gated.fusions.cv_rmse_deg;
    let ss = |k| cv[&k].pitch * cv[&k].pitch + cv[&k].roll * cv[&k].roll;
    assert_eq!(
        gated.fusions.default == FusionKind::Gain,
        ss(FusionKind::Gain) < ss(FusionKind::Weighted) * (1.0 - 1e-9)
    );

    // Clear errors: a prior search without a prior, a prior for other
    // sensors.
    let e = gonio(Some(ModelSearch::EmpiricalPrior), None).unwrap_err();
    assert!(matches!(e, CalibrationError::GainPrior(_)), "{e}");
    assert!(e.to_string().starts_with("gain_prior: "), "{e}");
    let mut broken = prior.clone();
    broken.roll.sensor[1].gain.sd = 0.0;
    let e = gonio(None, Some(broken)).unwrap_err();
    assert_eq!(
        e.to_string(),
        "gain_prior: roll: every prior mean must be finite and every spread positive"
    );
    let mut short = prior;
    short.pitch.sensor.pop();
    let e = gonio(None, Some(short)).unwrap_err();
    assert_eq!(
        e.to_string(),
        "gain_prior: pitch: the prior is for 3 sensors, the calibration has 4"
    );
}

/// The sensors' agreement on the unreferenced rows (docs/accuracy.md §13):
/// stored with the fusions, the same gain-model form (so the document fuses
/// identically streamed and offline after a JSON round trip), refits on
/// fewer sensors weigh it too, and a session without such rows gives
/// section 4's fit exactly. Bad options name `consistency`.
#[test]
fn consistency_rows_refine_the_prior_fit_and_are_stored_with_it() {
    // A recipient whose eq. (8) weights share both axes among sensors:
    // with one fused sensor the term is 0 (nothing to disagree with).
    let (new, prior) = new_recipient_and_prior(25);
    let gonio = |session: &Session, consistency, gain_prior: Option<PerAxis<AxisPrior>>| {
        calibrate(
            session,
            &CalibrationOptions {
                method: Method::Goniometer,
                gain_prior,
                consistency,
                ..CalibrationOptions::default()
            },
        )
    };
    let plain = gonio(&new.goniometer, None, Some(prior.clone())).unwrap();
    assert!(plain.fusions.consistency.is_none());
    assert!(
        !serde_json::to_string(&plain)
            .unwrap()
            .contains("consistency")
    );
    let opts = |rows| Some(ConsistencyOptions::new(rows));
    let cal = gonio(
        &new.goniometer,
        opts(ConsistencyRows::Transitions),
        Some(prior.clone()),
    )
    .unwrap();
    let f = &cal.fusions;
    let c = f.consistency.as_ref().expect("stored");
    // Four moves between five holds, ~2 s each at 100 Hz.
    assert_eq!((c.rows, c.groups), (ConsistencyRows::Transitions, 4));
    assert!(
        c.stats.rows > 400 && c.stats.rows < 1200,
        "{}",
        c.stats.rows
    );
    let all = gonio(
        &new.goniometer,
        opts(ConsistencyRows::Unreferenced),
        Some(prior.clone()),
    )
    .unwrap();
    let u = all.fusions.consistency.as_ref().unwrap();
    assert!(u.stats.rows > c.stats.rows && u.groups > c.groups, "{u:?}");
    // Same model form and prior, other coefficients, same eq. 8.
    let (g, g4) = (
        f.gain.as_ref().unwrap(),
        plain.fusions.gain.as_ref().unwrap(),
    );
    assert_eq!(g.pitch.terms, GainTerms::CrossSensorRate);
    assert_eq!(g.pitch.prior, g4.pitch.prior);
    assert_eq!(g.pitch.lambda, g4.pitch.lambda);
    assert_ne!(g.pitch.sensor_rate_s, g4.pitch.sensor_rate_s);
    assert_ne!(g.roll.sensor_rate_s, g4.roll.sensor_rate_s);
    assert_eq!(f.weighted, plain.fusions.weighted);
    assert_eq!(f.default, FusionKind::Gain);

    // Candidate W (section 13): about all sensors, the noise-ratio weight;
    // stored, and the first form's document names neither.
    let w_opts = ConsistencyOptions {
        about: ConsistencyMean::Uniform,
        weight_rule: ConsistencyWeight::NoiseRatio,
        ..ConsistencyOptions::new(ConsistencyRows::Transitions)
    };
    let w_cal = gonio(&new.goniometer, Some(w_opts), Some(prior.clone())).unwrap();
    let wc = w_cal.fusions.consistency.as_ref().unwrap();
    assert_eq!(
        (wc.about, wc.weight_rule),
        (w_opts.about, w_opts.weight_rule)
    );
    let w_gain = w_cal.fusions.gain.as_ref().unwrap();
    assert_ne!(w_gain.pitch.sensor_rate_s, g.pitch.sensor_rate_s);
    let first = serde_json::to_string(&cal).unwrap();
    assert!(
        !first.contains("about") && !first.contains("weight_rule"),
        "{first}"
    );

    for cal in [&cal, &w_cal] {
        assert!(check_streamed_equals_offline(cal, &new));
    }

    // A refit without a sensor weighs the same rows (not section 4's refit).
    let fewer = f.without(SensorMask(8)).unwrap();
    let mut dropped = f.clone();
    dropped.consistency = None;
    let fewer4 = dropped.without(SensorMask(8)).unwrap();
    let (r, r4) = (fewer.gain.unwrap(), fewer4.gain.unwrap());
    assert_eq!(r.roll.sensor_rate_s[3], 0.0);
    assert_ne!(r.roll.sensor_rate_s, r4.roll.sensor_rate_s);

    // No transitions in the session: section 4's fit exactly, with a warning.
    let frames = (0..new.goniometer.len())
        .filter(|&i| new.goniometer.label(i).is_some())
        .map(|i| new.goniometer.raw_frame(i))
        .collect();
    let holds = Session::new(new.goniometer.sensors().to_vec(), frames).unwrap();
    let none = gonio(
        &holds,
        opts(ConsistencyRows::Transitions),
        Some(prior.clone()),
    )
    .unwrap();
    let none4 = gonio(&holds, None, Some(prior.clone())).unwrap();
    assert_eq!(none.fusions, none4.fusions);
    assert!(none.fusions.consistency.is_none());
    assert!(
        none.warnings
            .iter()
            .any(|w| w.starts_with("consistency: no transitions rows")),
        "{:?}",
        none.warnings
    );

    // Bad options, each naming the option.
    let bad = |rows, scale: f64, method, gain_prior| {
        calibrate(
            &new.goniometer,
            &CalibrationOptions {
                method,
                gain_prior,
                consistency: Some(ConsistencyOptions {
                    scale,
                    ..ConsistencyOptions::new(rows)
                }),
                ..CalibrationOptions::default()
            },
        )
        .unwrap_err()
        .to_string()
    };
    let t = ConsistencyRows::Transitions;
    for scale in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = bad(t, scale, Method::Goniometer, Some(prior.clone()));
        assert!(
            e.starts_with("consistency: scale must be a positive"),
            "{e}"
        );
    }
    let e = bad(t, 1.0, Method::Goniometer, None);
    assert!(
        e.starts_with("consistency: ") && e.contains("gain_prior"),
        "{e}"
    );
    let e = bad(t, 1.0, Method::Mocap, Some(prior));
    assert!(e.starts_with("consistency: only a goniometer"), "{e}");
}

/// The document round-trips through JSON and fuses the mocap session
/// streamed exactly as offline (`test_support`); whether its gain model's
/// estimate ever differs from the weighted one's.
fn check_streamed_equals_offline(cal: &Calibration, new: &SimulatedRecipient) -> bool {
    super::test_support::assert_streamed_equals_offline(cal, &new.mocap, 97)
        .iter()
        .any(|x| x.estimate(FusionKind::Gain) != x.estimate(FusionKind::Weighted))
}
