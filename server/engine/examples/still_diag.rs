//! Still windows per 150 s wear recording of the long-term simulator, by
//! sensor noise, sway and propulsion (docs/drift.md, "Still windows"):
//! the default detector (stillness judged on 0.1 s block means) against
//! the one before it (0.02 g judged frame by frame: `block_s` = one frame).
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example still_diag
//! ```

use trunkcal_engine::drift::{StillConfig, still_windows};
use trunkcal_engine::drift_sweep::quantile;
use trunkcal_engine::simulate::longterm::{LongTermConfig, LongTermSim};
use trunkcal_engine::simulate::{SimConfig, SimError, TissueVariant};

fn main() -> Result<(), SimError> {
    println!(
        "| noise g | sway ° | propulsion | detector | windows min / median / max (4 seeds × 5 days) |"
    );
    println!("|---|---|---|---|---|");
    for (noise, sway, propulsion) in [
        (0.01, 0.7, false),
        (0.015, 0.7, false),
        (0.015, 1.2, false),
        (0.01, 0.7, true),
    ] {
        let default = StillConfig::default();
        let before = StillConfig {
            block_s: 0.01,
            max_std_g: 0.02,
            ..default
        };
        let bound = default.max_std_g;
        for (name, cfg) in [
            (format!("now: 0.1 s block means, {bound} g"), default),
            ("before: per frame, 0.02 g".to_string(), before),
        ] {
            let mut n = Vec::new();
            for seed in 1..=4u64 {
                let mut base = SimConfig {
                    seed,
                    mocap_trials: 6,
                    ..SimConfig::default()
                };
                base.realism.noise_g = noise;
                base.realism.sway_rms_deg = sway;
                if propulsion {
                    base.realism.variant = TissueVariant::Propulsion;
                }
                let sim = LongTermSim::new(LongTermConfig {
                    base,
                    days: 10,
                    wear_s: 150.0,
                    goniometer_every_days: 0,
                    migrations: vec![],
                })?;
                for day in [2u32, 4, 6, 8, 10] {
                    let w = still_windows(&sim.wear_session(day)?, &cfg).expect("valid config");
                    n.push(w.len() as f64);
                }
            }
            let q = |p| quantile(&mut n.clone(), p).unwrap_or(f64::NAN);
            println!(
                "| {noise} | {sway} | {propulsion} | {name} | {:.0} / {:.0} / {:.0} |",
                q(0.0),
                q(0.5),
                q(1.0)
            );
        }
    }
    Ok(())
}
