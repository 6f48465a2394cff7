//! One seed of the drift sweep, recording by recording (debugging aid for
//! docs/drift.md): per sensor the windows, the estimated rotation since the
//! baseline, the threshold, the true rotation and the status.
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example drift_trace -- SCENARIO VARIANT SEED
//! ```

use std::process::ExitCode;

use trunkcal_engine::calibration::{CalibrationOptions, calibrate};
use trunkcal_engine::drift::{DriftConfig, Recording, StillConfig, assess_drift, still_windows};
use trunkcal_engine::drift_sweep::{Scenario, SweepVariant, simulator};

fn main() -> ExitCode {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let (Some(sc), Some(v), Some(seed)) = (
        a.first()
            .and_then(|s| Scenario::ALL.into_iter().find(|x| x.name() == s)),
        a.get(1).and_then(|s| SweepVariant::from_name(s)),
        a.get(2).and_then(|s| s.parse::<u64>().ok()),
    ) else {
        eprintln!("usage: drift_trace SCENARIO VARIANT SEED");
        return ExitCode::from(2);
    };
    let (sim, wear_days) = simulator(sc, v, seed, 120).expect("simulator");
    let cal = calibrate(
        &sim.initial_session().expect("session"),
        &CalibrationOptions::default(),
    )
    .expect("calibration");
    let mut recs = Vec::new();
    for day in wear_days {
        let w = still_windows(
            &sim.wear_session(day).expect("wear"),
            &StillConfig::default(),
        )
        .expect("still");
        recs.push(Recording {
            time_s: day as f64 * 86_400.0,
            windows: w,
        });
        let a = assess_drift(&cal, &recs, &DriftConfig::default()).expect("assess");
        let truth = sim.truth(day).migration_deg;
        let last = a.recordings.last().expect("recording");
        let cells: Vec<String> = a
            .verdict
            .sensors
            .iter()
            .zip(&last.sensors)
            .zip(&truth)
            .map(|((s, d), t)| {
                format!(
                    "{:>2}w z{:>5} T{:.1} t{:>4.1} {}",
                    d.windows,
                    s.change_deg.map_or("-".into(), |c| format!("{c:.2}")),
                    s.threshold_deg,
                    t,
                    &format!("{:?}", s.status)[..3],
                )
            })
            .collect();
        println!("d{day:>3} {}", cells.join(" | "));
    }
    ExitCode::SUCCESS
}
