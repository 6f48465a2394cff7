//! Issue 11: the goniometer calibration with an empirical-Bayes prior from
//! other recipients' motion-capture calibrations, evaluated strictly
//! leave-one-recipient-out on simulated recipients (docs/accuracy.md,
//! section 4).
//!
//! For each tissue variant, subjects with seeds `seed..seed+subjects`: each
//! gets a motion-capture calibration (trials 0–4, the default search). Then
//! each subject's goniometer calibration is fitted once without a prior (the
//! default: the paper's weighted average) and once with the prior from the
//! *other* subjects' motion-capture calibrations, and both are scored on its
//! mocap trials 5–9 (RMSE = mean of pitch and roll).
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example gonio_prior -- \
//!     --variant all --subjects 30 [--search empirical_prior_cv] [--prior-variant standard]
//! ```
//! `--prior-variant V`: the prior comes from variant V's recipients (a
//! clinic whose tissue model is not the new recipient's).
//!
//! `--prior own` (docs/accuracy.md, section 6): instead, each subject's
//! goniometer calibration leans on its *own* motion-capture calibration
//! (`CalibrationOptions::own_prior`, the follow-up session of a recipient
//! calibrated in the lab before). `--moved-deg D`: module `seed mod n` is
//! turned by D° about (1, 1, 0.5) after the mocap calibration, i.e. in the
//! goniometer session and in the test trials it is scored on.
//! `--later-tissue softer`: the goniometer session and test trials come
//! from the same body with softer, slower tissue (gains ×0.93, lags ×1.3)
//! than the mocap calibrations saw.
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example gonio_prior -- \
//!     --variant all|held_out|NAME --subjects 30 --prior own [--moved-deg 10]
//! ```
//!
//! `--consistency transitions|unreferenced` (docs/accuracy.md, section 13):
//! each subject's goniometer calibration with the prior is fitted a second
//! time with the sensors' agreement on those unreferenced rows
//! (`CalibrationOptions::consistency`), and its columns are appended to the
//! line (the prior's columns unchanged, so the gain of the new rows is read
//! beside them), with the consistency rows per session (rows, runs, RMS own
//! pitch rate). `--consistency-about uniform`: about the unweighted mean
//! of all sensors (candidate V). `--consistency-weight noise_ratio`: the
//! weight times the measured noise ratio (candidate W). `--consistency-scale F`: its weight × F (a
//! diagnostic).
//!
//! Diagnostics used
//! while designing (not options of the service): `--sd-scale F` multiplies
//! every prior spread, `--rates off` zeroes the prior's lag terms,
//! `--oracle on` uses the recipient's *own* mocap calibration as its prior
//! (not leave-one-out: an upper bound on what a prior can give).

use rayon::prelude::*;
use trunkcal_engine::calibration::{
    BiasSearch, Calibration, CalibrationOptions, ConsistencyOptions, Method, PreFilterSearch,
    calibrate, evaluate,
};
use trunkcal_engine::fusion::{
    ConsistencyMean, ConsistencyRows, ConsistencyWeight, FusionKind, ModelSearch, PriorSource,
    empirical_prior,
};
use trunkcal_engine::replicate::own_prior_split;
use trunkcal_engine::session::TrialSet;
use trunkcal_engine::simulate::{SimConfig, TissueVariant, remount, simulate};

struct Args {
    variants: Vec<TissueVariant>,
    prior_variant: Option<TissueVariant>,
    subjects: usize,
    seed: u64,
    search: ModelSearch,
    /// Ablations (not options of the service): every prior spread × this
    /// (κ/τ² ∝ 1/scale²), and whether the prior's rate means are kept.
    sd_scale: f64,
    rates: bool,
    /// Diagnostic only (not leave-one-out): the recipient's *own* mocap
    /// model as the prior, an upper bound on what transfer can give.
    oracle: bool,
    /// The recipient's own earlier mocap calibration, not the others'.
    own: bool,
    moved_deg: f64,
    /// The goniometer session and test trials from softer tissue than the
    /// earlier mocap calibration saw.
    softer_later: bool,
    /// Also fit with the sensors' agreement on these rows (section 13).
    consistency: Option<ConsistencyOptions>,
}

/// The axis a moved module is turned about (its own frame).
const MOVED_AXIS: [f64; 3] = [1.0, 1.0, 0.5];

fn parse_variant(s: &str) -> Vec<TissueVariant> {
    if s == "all" {
        return TissueVariant::ALL.to_vec();
    }
    if s == "held_out" {
        return TissueVariant::HELD_OUT.to_vec();
    }
    vec![
        TissueVariant::EVERY
            .into_iter()
            .find(|v| v.name() == s)
            .unwrap_or_else(|| panic!("unknown variant {s}")),
    ]
}

fn args() -> Args {
    let mut a = Args {
        variants: vec![TissueVariant::Standard],
        prior_variant: None,
        subjects: 30,
        seed: 1,
        search: ModelSearch::EmpiricalPrior,
        sd_scale: 1.0,
        rates: true,
        oracle: false,
        own: false,
        moved_deg: 0.0,
        softer_later: false,
        consistency: None,
    };
    let mut consistency_scale = 1.0;
    let mut about = ConsistencyMean::Weighted;
    let mut weight_rule = ConsistencyWeight::PerObservation;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let v = it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--variant" => a.variants = parse_variant(&v),
            "--prior-variant" => a.prior_variant = Some(parse_variant(&v)[0]),
            "--subjects" => a.subjects = v.parse().expect("--subjects N"),
            "--seed" => a.seed = v.parse().expect("--seed N"),
            "--sd-scale" => a.sd_scale = v.parse().expect("--sd-scale F"),
            "--rates" => a.rates = v == "on",
            "--oracle" => a.oracle = v == "on",
            "--prior" => a.own = v == "own",
            "--moved-deg" => a.moved_deg = v.parse().expect("--moved-deg D"),
            "--later-tissue" => a.softer_later = v == "softer",
            "--consistency" => {
                let rows = ConsistencyRows::ALL
                    .into_iter()
                    .find(|r| r.name() == v)
                    .expect("--consistency transitions|unreferenced");
                a.consistency = Some(ConsistencyOptions::new(rows));
            }
            "--consistency-about" => {
                about = ConsistencyMean::ALL
                    .into_iter()
                    .find(|m| m.name() == v)
                    .expect("--consistency-about weighted|uniform");
            }
            "--consistency-weight" => {
                weight_rule = ConsistencyWeight::ALL
                    .into_iter()
                    .find(|m| m.name() == v)
                    .expect("--consistency-weight per_observation|noise_ratio");
            }
            "--consistency-scale" => {
                consistency_scale = v.parse().expect("--consistency-scale F");
            }
            "--search" => {
                a.search = ModelSearch::ALL
                    .into_iter()
                    .find(|s| s.name() == v && s.uses_prior())
                    .expect("--search empirical_prior|empirical_prior_cv")
            }
            _ => panic!("unknown flag {flag}"),
        }
    }
    if let Some(c) = &mut a.consistency {
        c.scale = consistency_scale;
        c.about = about;
        c.weight_rule = weight_rule;
    }
    a
}

/// One subject's run: seed, eq. 8 and default RMSE, whether the lean
/// decisions were right, and with consistency rows its RMSE and those rows
/// (rows, runs, RMS own pitch rate °/s, mean over sensors) and how many
/// sensors the fused output uses.
struct Run {
    seed: u64,
    weighted: f64,
    prior: f64,
    right: bool,
    consistency: Option<(f64, usize, usize, f64, f64, usize)>,
}

/// Mean ratio of means, per-subject min / median / max, not worse, worst.
fn summary(runs: &[Run], of: impl Fn(&Run) -> f64) -> String {
    let n = runs.len() as f64;
    let w = runs.iter().map(|r| r.weighted).sum::<f64>() / n;
    let p = runs.iter().map(&of).sum::<f64>() / n;
    let mut ratios: Vec<f64> = runs.iter().map(|r| of(r) / r.weighted).collect();
    ratios.sort_by(f64::total_cmp);
    let worst = runs
        .iter()
        .max_by(|x, y| (of(x) - x.weighted).total_cmp(&(of(y) - y.weighted)))
        .expect("subjects");
    let not_worse = runs.iter().filter(|r| of(r) <= r.weighted + 1e-3).count();
    format!(
        "{p:.3} | {:.3} | {:.3} / {:.3} / {:.3} | {not_worse}/{} | {:+.2}° (seed {})",
        p / w,
        ratios[0],
        ratios[ratios.len() / 2],
        ratios[ratios.len() - 1],
        runs.len(),
        of(worst) - worst.weighted,
        worst.seed,
    )
}

fn sim(variant: TissueVariant, seed: u64) -> trunkcal_engine::simulate::SimulatedRecipient {
    sim_with(variant, seed, false)
}

/// `softer`: the same body (mountings, sites, the same draws) with softer,
/// slower tissue, as weeks later (weight gained): gains ×0.93 and lags
/// ×1.3 of the default ranges (`--later-tissue softer`).
fn sim_with(
    variant: TissueVariant,
    seed: u64,
    softer: bool,
) -> trunkcal_engine::simulate::SimulatedRecipient {
    let mut config = SimConfig {
        seed,
        ..SimConfig::default()
    };
    config.realism.variant = variant;
    if softer {
        let t = &mut config.realism.tissue;
        t.chest_gain = t.chest_gain.map(|g| 0.93 * g);
        t.abdomen_gain = t.abdomen_gain.map(|g| 0.93 * g);
        t.lag_s = t.lag_s.map(|l| 1.3 * l);
    }
    simulate(&config).expect("simulation")
}

fn sites(r: &trunkcal_engine::simulate::SimulatedRecipient) -> Vec<String> {
    r.truth
        .sensors
        .iter()
        .map(|s| format!("{:?}", s.site))
        .collect()
}

/// Each subject's motion-capture calibration (trials 0–4, default search).
type Model = (Vec<String>, Calibration);

fn mocap_models(variant: TissueVariant, a: &Args) -> Vec<Model> {
    (0..a.subjects)
        .into_par_iter()
        .map(|i| {
            let r = sim(variant, a.seed + i as u64);
            let cal = calibrate(
                &r.mocap,
                &CalibrationOptions {
                    method: Method::Mocap,
                    trials: Some(TrialSet::parse("0-4").expect("valid")),
                    ..CalibrationOptions::default()
                },
            )
            .expect("mocap calibration");
            (sites(&r), cal)
        })
        .collect()
}

fn main() {
    let a = args();
    let test = TrialSet::parse("5-9").expect("valid");
    let mean = |m: &trunkcal_engine::calibration::Evaluation, k: FusionKind| {
        let m = &m.fusion[&k];
        0.5 * (m.pitch.rmse_deg + m.roll.rmse_deg)
    };
    println!(
        "variant | prior from | search | weighted RMSE° | prior RMSE° | ratio of means | per-subject ratio min / median / max | not worse | worst subject: prior − weighted | lean decisions right"
    );
    for &variant in &a.variants {
        // Own prior: the recipient's own variant, whatever `--prior-variant`.
        let from = if a.own {
            variant
        } else {
            a.prior_variant.unwrap_or(variant)
        };
        let models = mocap_models(from, &a);
        let runs: Vec<Run> = (0..a.subjects)
            .into_par_iter()
            .map(|i| {
                let seed = a.seed + i as u64;
                let r = sim_with(variant, seed, a.softer_later);
                let moved = seed as usize % r.goniometer.sensor_count();
                let (goniometer, later) = if a.moved_deg > 0.0 {
                    let turn = |s| remount(s, moved, MOVED_AXIS, a.moved_deg).expect("remount");
                    (turn(&r.goniometer), turn(&r.mocap))
                } else {
                    (r.goniometer.clone(), r.mocap.clone())
                };
                if a.own {
                    // The engine's follow-up fit, as `local replicate` runs it.
                    let (cal, e) = own_prior_split(
                        &models[i].1,
                        &goniometer,
                        &later,
                        Some(a.search),
                        PreFilterSearch::Off,
                        BiasSearch::Off,
                    )
                    .expect("goniometer calibration");
                    let used = cal.own_prior.as_ref().expect("leaned");
                    let right = used
                        .sensors
                        .iter()
                        .enumerate()
                        .all(|(k, s)| s.leaned == (a.moved_deg <= 0.0 || k != moved));
                    assert!(
                        a.consistency.is_none(),
                        "--consistency needs the others' prior"
                    );
                    return Run {
                        seed,
                        weighted: mean(&e, FusionKind::Weighted),
                        prior: mean(&e, e.default_fusion),
                        right,
                        consistency: None,
                    };
                }
                let own = sites(&r);
                // Leave this recipient out of its own prior (same seed =
                // same body, whichever variant the prior comes from).
                let sources: Vec<PriorSource<'_>> = models
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| if a.oracle { j == i } else { j != i })
                    .flat_map(|m| std::iter::repeat_n(m, if a.oracle { 3 } else { 1 }))
                    .map(|(_, (s, c))| PriorSource {
                        sites: s,
                        fusions: &c.fusions,
                    })
                    .collect();
                let mut prior = empirical_prior(&sources, &own).expect("prior");
                for s in prior.pitch.sensor.iter_mut().chain(&mut prior.roll.sensor) {
                    for m in [
                        &mut s.intercept_deg,
                        &mut s.gain,
                        &mut s.cross,
                        &mut s.rate_s,
                    ] {
                        m.sd *= a.sd_scale;
                    }
                    if !a.rates {
                        s.rate_s.mean = 0.0;
                    }
                }
                let gonio = |consistency| {
                    calibrate(
                        &goniometer,
                        &CalibrationOptions {
                            method: Method::Goniometer,
                            model_search: Some(a.search),
                            gain_prior: Some(prior.clone()),
                            consistency,
                            ..CalibrationOptions::default()
                        },
                    )
                    .expect("goniometer calibration")
                };
                let cal = gonio(None);
                let e = evaluate(&cal, &later, Some(&test)).expect("evaluation");
                if std::env::var("GP_DEBUG").is_ok() && i == 0 {
                    eprintln!(
                        "gonio gain pitch: {:?}",
                        cal.fusions.gain.as_ref().unwrap().pitch
                    );
                }
                let consistency = a.consistency.map(|c| {
                    let cal = gonio(Some(c));
                    let e = evaluate(&cal, &later, Some(&test)).expect("evaluation");
                    let c = cal.fusions.consistency.as_ref().expect("consistency rows");
                    let (st, n) = (&c.stats, cal.fusions.sensors);
                    // Own pitch rates: features 3 + 2n .. 3 + 3n.
                    let ms = (0..n)
                        .map(|k| {
                            let f = 3 + 2 * n + k;
                            st.xtx[f * st.dim + f] / st.rows as f64
                        })
                        .sum::<f64>()
                        / n as f64;
                    // Sensors the fused output uses (eq. 8 weight > 0),
                    // mean of the two axes: with one, the term is 0.
                    let used = |w: &[f64]| w.iter().filter(|&&v| v > 0.0).count() as f64;
                    let wt = &cal.fusions.weighted;
                    let fused = 0.5 * (used(&wt.pitch) + used(&wt.roll));
                    let single = [&wt.pitch, &wt.roll]
                        .into_iter()
                        .filter(|w| used(w) == 1.0)
                        .count();
                    if std::env::var("GP_DEBUG").is_ok() {
                        eprintln!("seed {seed}: fused sensors {:?} / {:?}", wt.pitch, wt.roll);
                    }
                    (
                        mean(&e, e.default_fusion),
                        st.rows,
                        c.groups,
                        ms.sqrt(),
                        fused,
                        single,
                    )
                });
                Run {
                    seed,
                    weighted: mean(&e, FusionKind::Weighted),
                    prior: mean(&e, e.default_fusion),
                    right: true,
                    consistency,
                }
            })
            .collect();
        let n = runs.len() as f64;
        let w = runs.iter().map(|r| r.weighted).sum::<f64>() / n;
        let right = runs.iter().filter(|r| r.right).count();
        let from = if a.own {
            "own mocap".to_string()
        } else {
            a.prior_variant.unwrap_or(variant).name().to_string()
        };
        let mut line = format!(
            "{} | {from} | {} | {w:.3} | {} | {right}/{}",
            variant.name(),
            a.search.name(),
            summary(&runs, |r| r.prior),
            runs.len(),
        );
        if let Some(c) = a.consistency {
            let of = |r: &Run| r.consistency.expect("consistency run");
            let avg = |f: &dyn Fn(&Run) -> f64| runs.iter().map(f).sum::<f64>() / n;
            line += &format!(
                " | consistency {} about {}, {} ×{} | {} | rows {:.0}, runs {:.1}, RMS own pitch rate {:.1}°/s, fused sensors {:.2} ({} of {} axes use one)",
                c.rows.name(),
                c.about.name(),
                c.weight_rule.name(),
                c.scale,
                summary(&runs, |r| of(r).0),
                avg(&|r| of(r).1 as f64),
                avg(&|r| of(r).2 as f64),
                avg(&|r| of(r).3),
                avg(&|r| of(r).4),
                runs.iter().map(|r| of(r).5).sum::<usize>(),
                2 * runs.len(),
            );
        }
        println!("{line}");
    }
}
