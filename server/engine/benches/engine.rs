//! Engine benchmarks: the rotation fits, a whole calibration and run-time
//! fusion, all on the seeded simulator's mocap session (seed 1: 10 trials,
//! 6 sensors, 100 Hz). Targets and results are in `BENCHMARKS.md`.
//!
//! Run with `cargo bench -p trunkcal-engine --bench engine`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use trunkcal_engine::calibration::{
    BiasSearch, Calibration, CalibrationOptions, PreFilterSearch, calibrate,
};
use trunkcal_engine::fit::{RotationSamples, Solver, fit_rotation};
use trunkcal_engine::fusion::{ModelSearch, StreamState};
use trunkcal_engine::inclination::Inclination;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, simulate};

/// Frames timed per iteration of the fusion benchmark.
const FUSE_FRAMES: usize = 10_000;

fn session() -> Session {
    simulate(&SimConfig {
        seed: 1,
        ..SimConfig::default()
    })
    .expect("the default simulation is valid")
    .mocap
}

/// Each sensor's training samples on trials 0–4, built the way
/// `calibration::calibrate` builds them: every frame with a known reference.
fn training_samples(session: &Session) -> Vec<RotationSamples> {
    let rows: Vec<usize> = (0..session.len())
        .filter(|&i| session.trial(i) < 5 && session.reference(i).is_some())
        .collect();
    (0..session.sensor_count())
        .map(|k| {
            RotationSamples::new(rows.iter().map(|&i| {
                let r = session.reference(i).expect("filtered on a known reference");
                (session.reading(i, k).0, Inclination::from_trunk_angles(r))
            }))
        })
        .collect()
}

fn fit_all(samples: &[RotationSamples], solver: Solver) -> f64 {
    samples
        .iter()
        .map(|s| fit_rotation(s, solver).expect("training rows exist").cost)
        .sum()
}

fn bench_fit(c: &mut Criterion) {
    let session = session();
    let samples = training_samples(&session);
    let mut group = c.benchmark_group("fit");
    group.bench_function("exact_6_sensors", |b| {
        b.iter(|| fit_all(black_box(&samples), Solver::Exact))
    });
    // Building the samples (normalised readings, and the reference
    // up-vectors that the Wahba start uses): outside `exact_6_sensors`, but
    // part of every calibration.
    group.bench_function("samples_6_sensors", |b| {
        b.iter(|| training_samples(black_box(&session)))
    });
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(10));
    group.bench_function("paper_6_sensors_50_starts", |b| {
        b.iter(|| {
            fit_all(
                black_box(&samples),
                Solver::Paper {
                    starts: 50,
                    seed: 1,
                },
            )
        })
    });
    group.finish();
}

/// The calibration of engines before issue 11's model search: one common
/// rate term, the conservative rule.
fn conservative() -> CalibrationOptions {
    CalibrationOptions {
        model_search: Some(ModelSearch::Conservative),
        ..CalibrationOptions::default()
    }
}

fn bench_calibrate(c: &mut Criterion) {
    let session = session();
    let opts = conservative();
    let mut group = c.benchmark_group("calibrate");
    group.sample_size(20);
    group.bench_function("mocap_exact", |b| {
        b.iter(|| calibrate(black_box(&session), &opts).expect("calibrates"))
    });
    // Issue 11, round 2: today's default, per-sensor rate terms chosen by
    // the plain CV minimum, with the nested CV of that choice.
    let default = CalibrationOptions::default();
    group.bench_function("mocap_exact_cv_minimum", |b| {
        b.iter(|| calibrate(black_box(&session), &default).expect("calibrates"))
    });
    // Issue 11: the conservative calibration with the pre-filter search (no
    // filter and four cut-offs, each a whole fusion fit with its CV).
    let search = CalibrationOptions {
        prefilter: PreFilterSearch::CrossValidated,
        ..conservative()
    };
    group.bench_function("mocap_exact_prefilter_cv", |b| {
        b.iter(|| calibrate(black_box(&session), &search).expect("calibrates"))
    });
    // Issue 11, docs/accuracy.md §10 and §14: today's default with the
    // accelerometer offsets, λ by the sensors' own CV (`cv`) or by the whole
    // fusion fit of each λ (`joint`, five whole fits).
    for (name, bias) in [
        ("mocap_exact_cv_minimum_bias_cv", BiasSearch::CrossValidated),
        ("mocap_exact_cv_minimum_bias_joint", BiasSearch::Joint),
    ] {
        let opts = CalibrationOptions {
            bias,
            ..CalibrationOptions::default()
        };
        group.bench_function(name, |b| {
            b.iter(|| calibrate(black_box(&session), &opts).expect("calibrates"))
        });
    }
    group.finish();
}

fn bench_fuse(c: &mut Criterion) {
    let session = session();
    let plain: Calibration = calibrate(&session, &conservative()).expect("calibrates");
    // Issue 11: the same frames through a calibration with a 4 Hz pre-filter.
    let filtered: Calibration = calibrate(
        &session,
        &CalibrationOptions {
            prefilter: PreFilterSearch::Fixed { cutoff_hz: 4.0 },
            ..conservative()
        },
    )
    .expect("calibrates");
    // Issue 11, round 2: today's default calibration, whose gain model has
    // per-sensor rate terms on this session.
    let rates: Calibration =
        calibrate(&session, &CalibrationOptions::default()).expect("calibrates");
    // Real consecutive frames from the test half (trials 5–9), so the rate
    // smoother sees a genuine stream.
    let start = (0..session.len())
        .find(|&i| session.trial(i) >= 5)
        .expect("test trials exist");
    let frames = start..(start + FUSE_FRAMES).min(session.len());
    let mut group = c.benchmark_group("fuse");
    group.throughput(Throughput::Elements(frames.len() as u64));
    for (name, cal) in [
        ("6_sensors", &plain),
        ("6_sensors_prefilter", &filtered),
        ("6_sensors_sensor_rates", &rates),
    ] {
        let fuser = cal.fuser().expect("compiles");
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut state = StreamState::default();
                let mut sum = 0.0;
                for i in frames.clone() {
                    let f = fuser.fuse(
                        session.t(i),
                        black_box(session.frame_readings(i)),
                        &mut state,
                    );
                    if let Some(e) = f.estimate(fuser.default_kind()) {
                        sum += e.pitch.0 + e.roll.0;
                    }
                }
                sum
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_fit, bench_calibrate, bench_fuse);
criterion_main!(benches);
