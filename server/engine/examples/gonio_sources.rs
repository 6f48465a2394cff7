//! Issue 11, the first goniometer session (docs/accuracy.md, section 9,
//! step 1): where a goniometer calibration's test error comes from. For
//! each simulated recipient the goniometer calibration (the default,
//! eq. 8's weighted average) is scored on mocap trials 5–9 as fitted, and
//! with one part swapped for what the simulator knows or what the same
//! recipient's mocap calibration (trials 0–4) found:
//!
//! - rotations: the simulator's true `R_k`, the mocap fit's, or the
//!   goniometer fit without operator error (`goniometer_error_deg = 0`,
//!   every other draw the same);
//! - eq. (8) weights: uniform, or the mocap calibration's.
//!
//! It also prints how far the fitted rotations are from the truth, split
//! into the rotation common to all sensors (mean of the error rotation
//! vectors, trunk frame) and what is left per sensor.
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example gonio_sources -- --variant standard --subjects 30
//! ```
//!
//! `--candidates on` instead evaluates section 9's weight candidates (fixed
//! before this was run): the goniometer calibration's eq. (8) weights
//! replaced by ½ eq. 8 + ½ uniform (A), the other recipients' mean mocap
//! weights per site (B), ½ eq. 8 + ½ those (C), and eq. 8 mixed toward
//! either by α ∈ {0, ¼, ½, ¾, 1} chosen by leave-one-hold-out CV of the
//! whole calibration (D: toward the site means, E: toward uniform).
//! `--variant all` runs every tissue variant.
//!
//! `--rounds N`: the goniometer session records the five holds N times
//! (`ProtocolParams::goniometer_rounds`). `--hold-seconds S`: the training
//! length of each hold. `--hold-check SLIP_DEG`: leave-one-hold-out errors
//! of each hold, as simulated and with one hold's target SLIP_DEG off.

use nalgebra::{Matrix3, Rotation3, Vector3};
use rayon::prelude::*;
use trunkcal_engine::calibration::{Calibration, CalibrationOptions, Method, calibrate, evaluate};
use trunkcal_engine::fusion::FusionKind;
use trunkcal_engine::session::{Session, TrialSet};
use trunkcal_engine::simulate::{SimConfig, SimulatedRecipient, TissueVariant, simulate};

fn sim(variant: TissueVariant, seed: u64, operator_error: bool) -> SimulatedRecipient {
    sim_rounds(variant, seed, operator_error, 1)
}

/// `rounds`: the goniometer protocol's five holds recorded that many times.
fn sim_rounds(
    variant: TissueVariant,
    seed: u64,
    operator_error: bool,
    rounds: u32,
) -> SimulatedRecipient {
    let mut config = SimConfig {
        seed,
        ..SimConfig::default()
    };
    config.realism.variant = variant;
    config.protocol.goniometer_rounds = rounds;
    if !operator_error {
        config.realism.goniometer_error_deg = 0.0;
    }
    simulate(&config).expect("simulation")
}

fn matrix(m: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m[i][j])
}

/// Test RMSE (mean of pitch and roll) of the weighted fusion.
fn score(cal: &Calibration, test: &Session) -> f64 {
    let trials = TrialSet::parse("5-9").expect("valid");
    let e = evaluate(cal, test, Some(&trials)).expect("evaluation");
    let m = &e.fusion[&FusionKind::Weighted];
    0.5 * (m.pitch.rmse_deg + m.roll.rmse_deg)
}

fn with_rotations(cal: &Calibration, rotations: &[Matrix3<f64>]) -> Calibration {
    let mut c = cal.clone();
    for (s, r) in c.sensors.iter_mut().zip(rotations) {
        s.matrix = std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)]));
    }
    c
}

fn with_weights(cal: &Calibration, pitch: &[f64], roll: &[f64]) -> Calibration {
    let mut c = cal.clone();
    c.fusions.weighted.pitch = pitch.to_vec();
    c.fusions.weighted.roll = roll.to_vec();
    c
}

/// The error rotations `R_fit R_trueᵀ` (trunk frame) as rotation vectors,
/// degrees: mean |common| and mean |per-sensor residual|.
fn rotation_errors(fit: &[Matrix3<f64>], truth: &[Matrix3<f64>]) -> (f64, f64, f64) {
    let v: Vec<Vector3<f64>> = fit
        .iter()
        .zip(truth)
        .map(|(f, t)| Rotation3::from_matrix_unchecked(f * t.transpose()).scaled_axis())
        .collect();
    let n = v.len() as f64;
    let common = v.iter().sum::<Vector3<f64>>() / n;
    let total = v.iter().map(|x| x.norm()).sum::<f64>() / n;
    let rest = v.iter().map(|x| (x - common).norm()).sum::<f64>() / n;
    (
        total.to_degrees(),
        common.norm().to_degrees(),
        rest.to_degrees(),
    )
}

/// Per subject: the scores of [`COLUMNS`], the rotation errors of three
/// fits, and the weights' distances to uniform and to the mocap fit's.
type SubjectRow = (Vec<f64>, [(f64, f64, f64); 3], [f64; 2]);

const COLUMNS: [&str; 12] = [
    "gonio as fitted",
    "gonio, no operator error",
    "gonio weights, true R",
    "gonio weights, mocap R",
    "uniform weights",
    "mocap weights",
    "no op. error, uniform w",
    "no op. error, mocap w",
    "true R, uniform w",
    "true R, mocap w",
    "mocap calibration (weighted)",
    "mocap calibration (default)",
];

fn main() {
    let mut variants = vec![TissueVariant::Standard];
    let mut subjects = 30usize;
    let mut cands = false;
    let mut check: Option<f64> = None;
    let mut rounds = 1u32;
    let mut hold_seconds = trunkcal_engine::calibration::DEFAULT_HOLD_SECONDS;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let v = it.next().expect("flag value");
        match flag.as_str() {
            "--variant" if v == "all" => variants = TissueVariant::ALL.to_vec(),
            "--variant" => {
                variants = vec![
                    TissueVariant::ALL
                        .into_iter()
                        .find(|x| x.name() == v)
                        .expect("variant"),
                ]
            }
            "--candidates" => cands = v == "on",
            "--hold-check" => check = Some(v.parse().expect("--hold-check SLIP_DEG")),
            "--rounds" => rounds = v.parse().expect("--rounds N"),
            "--hold-seconds" => hold_seconds = v.parse().expect("--hold-seconds S"),
            "--subjects" => subjects = v.parse().expect("--subjects N"),
            _ => panic!("unknown flag {flag}"),
        }
    }
    if rounds > 1 && cands {
        // `--candidates on --rounds N`: N rounds against one, per subject.
        for v in variants {
            compare_rounds(v, subjects, rounds);
        }
        return;
    }
    if let Some(slip) = check {
        for v in variants {
            hold_check(v, subjects, slip);
        }
        return;
    }
    if cands {
        for v in variants {
            candidates(v, subjects);
        }
        return;
    }
    let variant = variants[0];
    let gonio = CalibrationOptions {
        method: Method::Goniometer,
        hold_seconds,
        ..CalibrationOptions::default()
    };
    let rows: Vec<SubjectRow> = (1..=subjects as u64)
        .into_par_iter()
        .map(|seed| {
            let r = sim_rounds(variant, seed, true, rounds);
            let r0 = sim_rounds(variant, seed, false, rounds);
            let g = calibrate(&r.goniometer, &gonio).expect("goniometer");
            let g0 = calibrate(&r0.goniometer, &gonio).expect("goniometer, no error");
            let m = calibrate(
                &r.mocap,
                &CalibrationOptions {
                    method: Method::Mocap,
                    trials: Some(TrialSet::parse("0-4").expect("valid")),
                    ..CalibrationOptions::default()
                },
            )
            .expect("mocap");
            let rot = |c: &Calibration| -> Vec<Matrix3<f64>> {
                c.sensors.iter().map(|s| matrix(&s.matrix)).collect()
            };
            let truth: Vec<Matrix3<f64>> = r
                .truth
                .sensors
                .iter()
                .map(|s| matrix(&s.rotation))
                .collect();
            let n = g.sensors.len();
            let uniform = vec![1.0 / n as f64; n];
            let (mw_p, mw_r) = (&m.fusions.weighted.pitch, &m.fusions.weighted.roll);
            let test = &r.mocap;
            let mut mocap_default =
                evaluate(&m, test, Some(&TrialSet::parse("5-9").unwrap())).expect("evaluation");
            let md = mocap_default
                .fusion
                .remove(&mocap_default.default_fusion)
                .unwrap();
            let scores = vec![
                score(&g, test),
                score(&g0, test),
                score(&with_rotations(&g, &truth), test),
                score(&with_rotations(&g, &rot(&m)), test),
                score(&with_weights(&g, &uniform, &uniform), test),
                score(&with_weights(&g, mw_p, mw_r), test),
                score(&with_weights(&g0, &uniform, &uniform), test),
                score(&with_weights(&g0, mw_p, mw_r), test),
                score(
                    &with_weights(&with_rotations(&g, &truth), &uniform, &uniform),
                    test,
                ),
                score(&with_weights(&with_rotations(&g, &truth), mw_p, mw_r), test),
                score(&m, test),
                0.5 * (md.pitch.rmse_deg + md.roll.rmse_deg),
            ];
            let errs = [
                rotation_errors(&rot(&g), &truth),
                rotation_errors(&rot(&g0), &truth),
                rotation_errors(&rot(&m), &truth),
            ];
            let gw = &g.fusions.weighted;
            let dist = |a: &[f64], b: &[f64]| -> f64 {
                a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>()
            };
            let wdist = [
                0.5 * (dist(&gw.pitch, &uniform) + dist(&gw.roll, &uniform)),
                0.5 * (dist(&gw.pitch, mw_p) + dist(&gw.roll, mw_r)),
            ];
            (scores, errs, wdist)
        })
        .collect();
    let k = rows.len() as f64;
    println!(
        "variant {}, {subjects} subjects, {rounds} round(s) of goniometer holds",
        variant.name()
    );
    println!("test RMSE° (mean of pitch and roll, weighted fusion, mocap trials 5-9):");
    let base = rows.iter().map(|r| r.0[0]).sum::<f64>() / k;
    for (c, name) in COLUMNS.iter().enumerate() {
        let mean = rows.iter().map(|r| r.0[c]).sum::<f64>() / k;
        let better = rows.iter().filter(|r| r.0[c] < r.0[0] - 1e-3).count();
        println!(
            "  {name:30} {mean:.3}  ×{:.3}  better than as fitted on {better}/{}",
            mean / base,
            rows.len()
        );
    }
    println!("rotation error vs truth, degrees (mean over subjects of the mean over sensors):");
    for (i, name) in ["gonio", "gonio, no operator error", "mocap"]
        .iter()
        .enumerate()
    {
        let m = |f: fn(&(f64, f64, f64)) -> f64| rows.iter().map(|r| f(&r.1[i])).sum::<f64>() / k;
        println!(
            "  {name:30} |error| {:.3}  |common| {:.3}  |per-sensor rest| {:.3}",
            m(|e| e.0),
            m(|e| e.1),
            m(|e| e.2)
        );
    }
    println!(
        "eq. 8 weights of the goniometer fit, L1 distance (mean of axes): to uniform {:.3}, to the mocap fit's {:.3}",
        rows.iter().map(|r| r.2[0]).sum::<f64>() / k,
        rows.iter().map(|r| r.2[1]).sum::<f64>() / k
    );
}

const ALPHAS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];

fn mix(a: &[f64], b: &[f64], alpha: f64) -> Vec<f64> {
    a.iter()
        .zip(b)
        .map(|(x, y)| (1.0 - alpha) * x + alpha * y)
        .collect()
}

/// The holds of a goniometer session: maximal runs of one label, as
/// (first row, one past the last).
fn holds(s: &Session) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    let mut i = 0;
    while i < s.len() {
        if s.label(i).is_none() {
            i += 1;
            continue;
        }
        let start = i;
        while i < s.len() && s.label(i) == s.label(start) {
            i += 1;
        }
        out.push((start, i));
    }
    out
}

fn sub_session(s: &Session, keep: impl Fn(usize) -> bool) -> Session {
    let frames = (0..s.len())
        .filter(|&i| keep(i))
        .map(|i| s.raw_frame(i))
        .collect();
    Session::new(s.sensors().to_vec(), frames).expect("sub-session")
}

/// α chosen by leave-one-hold-out CV: the whole goniometer calibration
/// refitted without each hold, its eq. 8 weights mixed toward `target`,
/// scored on the held-out hold's training rows (the first `hold_seconds`).
fn cv_alpha(s: &Session, opts: &CalibrationOptions, target: &[[f64; 6]; 2]) -> f64 {
    let mut sse = [0.0f64; ALPHAS.len()];
    for (a, b) in holds(s) {
        let train = sub_session(s, |i| i < a || i >= b);
        let t0 = s.t(a);
        let held = sub_session(s, |i| i >= a && i < b && s.t(i) - t0 < opts.hold_seconds);
        let cal = calibrate(&train, opts).expect("fold calibration");
        let n = cal.sensors.len();
        for (j, &alpha) in ALPHAS.iter().enumerate() {
            let w = &cal.fusions.weighted;
            let c = with_weights(
                &cal,
                &mix(&w.pitch, &target[0][..n], alpha),
                &mix(&w.roll, &target[1][..n], alpha),
            );
            let e = evaluate(&c, &held, Some(&TrialSet::parse("0").expect("valid")))
                .expect("fold evaluation");
            let m = &e.fusion[&FusionKind::Weighted];
            sse[j] += e.samples as f64 * (m.pitch.rmse_deg.powi(2) + m.roll.rmse_deg.powi(2));
        }
    }
    let best = (0..ALPHAS.len())
        .min_by(|&x, &y| sse[x].total_cmp(&sse[y]).then(x.cmp(&y)))
        .expect("alphas");
    ALPHAS[best]
}

const CANDIDATES: [&str; 5] = [
    "A half_uniform",
    "B site_mean",
    "C half_site",
    "D cv_site",
    "E cv_uniform",
];

fn candidates(variant: TissueVariant, subjects: usize) {
    let gonio = CalibrationOptions {
        method: Method::Goniometer,
        ..CalibrationOptions::default()
    };
    let test = TrialSet::parse("5-9").expect("valid");
    let sims: Vec<SimulatedRecipient> = (1..=subjects as u64)
        .into_par_iter()
        .map(|seed| sim(variant, seed, true))
        .collect();
    // Every subject's mocap eq. 8 weights (trials 0–4); sensor k sits at
    // site k mod 6, so index = site.
    let mocap_w: Vec<[[f64; 6]; 2]> = sims
        .par_iter()
        .map(|r| {
            let m = calibrate(
                &r.mocap,
                &CalibrationOptions {
                    method: Method::Mocap,
                    trials: Some(test_train()),
                    ..CalibrationOptions::default()
                },
            )
            .expect("mocap");
            assert_eq!(m.sensors.len(), 6, "one sensor per site");
            let w = &m.fusions.weighted;
            [
                std::array::from_fn(|k| w.pitch[k]),
                std::array::from_fn(|k| w.roll[k]),
            ]
        })
        .collect();
    let runs: Vec<(u64, f64, Vec<f64>, [f64; 2])> = sims
        .par_iter()
        .enumerate()
        .map(|(i, r)| {
            let mut site = [[0.0; 6]; 2];
            for (_, w) in mocap_w.iter().enumerate().filter(|&(j, _)| j != i) {
                for a in 0..2 {
                    for k in 0..6 {
                        site[a][k] += w[a][k];
                    }
                }
            }
            for a in &mut site {
                let s: f64 = a.iter().sum();
                a.iter_mut().for_each(|x| *x /= s);
            }
            let uniform = [[1.0 / 6.0; 6]; 2];
            let g = calibrate(&r.goniometer, &gonio).expect("goniometer");
            let w = &g.fusions.weighted;
            let score_mix = |target: &[[f64; 6]; 2], alpha: f64| {
                let c = with_weights(
                    &g,
                    &mix(&w.pitch, &target[0], alpha),
                    &mix(&w.roll, &target[1], alpha),
                );
                let e = evaluate(&c, &r.mocap, Some(&test)).expect("evaluation");
                let m = &e.fusion[&FusionKind::Weighted];
                0.5 * (m.pitch.rmse_deg + m.roll.rmse_deg)
            };
            let a_site = cv_alpha(&r.goniometer, &gonio, &site);
            let a_uni = cv_alpha(&r.goniometer, &gonio, &uniform);
            (
                i as u64 + 1,
                score(&g, &r.mocap),
                vec![
                    score_mix(&uniform, 0.5),
                    score_mix(&site, 1.0),
                    score_mix(&site, 0.5),
                    score_mix(&site, a_site),
                    score_mix(&uniform, a_uni),
                ],
                [a_site, a_uni],
            )
        })
        .collect();
    let n = runs.len() as f64;
    let w = runs.iter().map(|r| r.1).sum::<f64>() / n;
    println!(
        "{}: eq. 8 {w:.3}° | candidate: mean RMSE°, ratio of means, not worse, worst subject (candidate − eq. 8)",
        variant.name()
    );
    for (c, name) in CANDIDATES.iter().enumerate() {
        let m = runs.iter().map(|r| r.2[c]).sum::<f64>() / n;
        let worst = runs
            .iter()
            .max_by(|x, y| (x.2[c] - x.1).total_cmp(&(y.2[c] - y.1)))
            .expect("subjects");
        let not_worse = runs.iter().filter(|r| r.2[c] <= r.1 + 1e-3).count();
        println!(
            "  {name:14} {m:.3} ×{:.3} {not_worse}/{} {:+.2}° (seed {})",
            m / w,
            runs.len(),
            worst.2[c] - worst.1,
            worst.0
        );
    }
    for (j, name) in ["D", "E"].iter().enumerate() {
        let counts: Vec<usize> = ALPHAS
            .iter()
            .map(|&a| runs.iter().filter(|r| r.3[j] == a).count())
            .collect();
        println!("  {name}: subjects per α {ALPHAS:?}: {counts:?}");
    }
}

fn test_train() -> TrialSet {
    TrialSet::parse("0-4").expect("valid")
}

/// Leave-one-hold-out: the whole calibration refitted without each hold,
/// and the fused (eq. 8) error on that hold's training rows, √(pitch² +
/// roll²) of its RMSE (a hold is static: ≈ the size of its mean error).
fn loho_errors(s: &Session, opts: &CalibrationOptions) -> Vec<f64> {
    holds(s)
        .into_iter()
        .map(|(a, b)| {
            let train = sub_session(s, |i| i < a || i >= b);
            let t0 = s.t(a);
            let held = sub_session(s, |i| i >= a && i < b && s.t(i) - t0 < opts.hold_seconds);
            let cal = calibrate(&train, opts).expect("fold calibration");
            let e = evaluate(&cal, &held, Some(&TrialSet::parse("0").expect("valid")))
                .expect("fold evaluation");
            let m = &e.fusion[&FusionKind::Weighted];
            m.pitch.rmse_deg.hypot(m.roll.rmse_deg)
        })
        .collect()
}

/// The session with hold `h`'s reference pitch moved by `deg` (the operator
/// read the wrong mark on one hold).
fn slipped(s: &Session, h: usize, deg: f64) -> Session {
    let (a, b) = holds(s)[h];
    let frames = (0..s.len())
        .map(|i| {
            let mut f = s.raw_frame(i);
            if i >= a && i < b {
                f.ref_pitch = f.ref_pitch.map(|p| p + deg);
            }
            f
        })
        .collect();
    Session::new(s.sensors().to_vec(), frames).expect("slipped session")
}

fn quantiles(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    format!(
        "median {:.2}, 90 % {:.2}, max {:.2}",
        q(0.5),
        q(0.9),
        q(1.0)
    )
}

/// The distribution of each subject's largest leave-one-hold-out error,
/// as simulated and with one hold's target `slip` degrees off in pitch
/// (hold `seed mod 5`), and what dropping the worst hold does to the test
/// error of the slipped calibration.
fn hold_check(variant: TissueVariant, subjects: usize, slip: f64) {
    let gonio = CalibrationOptions {
        method: Method::Goniometer,
        ..CalibrationOptions::default()
    };
    let runs: Vec<(f64, f64, bool, [f64; 3])> = (1..=subjects as u64)
        .into_par_iter()
        .map(|seed| {
            let r = sim(variant, seed, true);
            let clean = loho_errors(&r.goniometer, &gonio);
            let h = seed as usize % 5;
            let bad = slipped(&r.goniometer, h, slip);
            let e = loho_errors(&bad, &gonio);
            let worst = (0..e.len()).max_by(|&x, &y| e[x].total_cmp(&e[y])).unwrap();
            let (a, b) = holds(&bad)[worst];
            let dropped = sub_session(&bad, |i| i < a || i >= b);
            let fit = |s: &Session| calibrate(s, &gonio).expect("goniometer");
            (
                clean.iter().copied().fold(0.0, f64::max),
                e[worst],
                worst == h,
                [
                    score(&fit(&r.goniometer), &r.mocap),
                    score(&fit(&bad), &r.mocap),
                    score(&fit(&dropped), &r.mocap),
                ],
            )
        })
        .collect();
    let n = runs.len() as f64;
    let mean = |i: usize| runs.iter().map(|r| r.3[i]).sum::<f64>() / n;
    println!(
        "{}: largest leave-one-hold-out error per subject, as simulated: {}; with a {slip}° slip: {}; the slipped hold is the largest on {}/{}; test RMSE° as simulated {:.3}, slipped {:.3}, slipped without its largest hold {:.3}",
        variant.name(),
        quantiles(runs.iter().map(|r| r.0).collect()),
        quantiles(runs.iter().map(|r| r.1).collect()),
        runs.iter().filter(|r| r.2).count(),
        runs.len(),
        mean(0),
        mean(1),
        mean(2),
    );
}

/// Each subject's goniometer calibration (eq. 8) from one round of holds
/// and from `rounds` rounds, both scored on mocap trials 5–9.
fn compare_rounds(variant: TissueVariant, subjects: usize, rounds: u32) {
    let gonio = CalibrationOptions {
        method: Method::Goniometer,
        ..CalibrationOptions::default()
    };
    let runs: Vec<(u64, f64, f64)> = (1..=subjects as u64)
        .into_par_iter()
        .map(|seed| {
            let fit = |n: u32| {
                let r = sim_rounds(variant, seed, true, n);
                score(
                    &calibrate(&r.goniometer, &gonio).expect("goniometer"),
                    &r.mocap,
                )
            };
            (seed, fit(1), fit(rounds))
        })
        .collect();
    let n = runs.len() as f64;
    let (one, more) = (
        runs.iter().map(|r| r.1).sum::<f64>() / n,
        runs.iter().map(|r| r.2).sum::<f64>() / n,
    );
    let worst = runs
        .iter()
        .max_by(|x, y| (x.2 - x.1).total_cmp(&(y.2 - y.1)))
        .expect("subjects");
    println!(
        "{}: eq. 8 from 1 round {one:.3}°, from {rounds} rounds {more:.3}° (×{:.3}); not worse {}/{}; worst subject {:+.2}° (seed {})",
        variant.name(),
        more / one,
        runs.iter().filter(|r| r.2 <= r.1 + 1e-3).count(),
        runs.len(),
        worst.2 - worst.1,
        worst.0
    );
}
