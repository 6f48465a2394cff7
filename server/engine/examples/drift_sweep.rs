//! The drift monitor's evaluation over many simulated recipients (issue 14;
//! results in docs/drift.md):
//!
//! ```text
//! cargo run --release -p trunkcal-engine --example drift_sweep -- \
//!     [--seeds 20] [--first-seed 1] [--days 120] \
//!     [--variant standard|noisy|every_third_day|hysteresis|directional_gain|
//!                angle_dependent_gain|irregular_wear|all]... \
//!     [--scenario jump_and_slow|vertical|all]... [--still-max-std-g G] [--json]
//! ```
//!
//! Prints one line per seed as it finishes, then the distribution over the
//! seeds as markdown tables (or everything as JSON with `--json`).

use std::process::ExitCode;

use trunkcal_engine::drift_sweep::{
    Distribution, DriftSweepOptions, DriftSweepRun, Scenario, SweepVariant, drift_sweep,
    summarise_drift_sweep,
};

fn parse(args: &[String]) -> Result<(DriftSweepOptions, bool), String> {
    let mut opts = DriftSweepOptions::default();
    let (mut variants, mut scenarios, mut json) = (Vec::new(), Vec::new(), false);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--seeds" => opts.seeds = value()?.parse().map_err(|e| format!("--seeds: {e}"))?,
            "--first-seed" => {
                opts.first_seed = value()?.parse().map_err(|e| format!("--first-seed: {e}"))?
            }
            "--days" => opts.days = value()?.parse().map_err(|e| format!("--days: {e}"))?,
            "--variant" => match value()?.as_str() {
                "all" => variants.extend(SweepVariant::ALL),
                v => variants.push(
                    SweepVariant::from_name(v).ok_or_else(|| format!("unknown variant {v:?}"))?,
                ),
            },
            "--scenario" => match value()?.as_str() {
                "all" => scenarios.extend(Scenario::ALL),
                s => scenarios.push(
                    Scenario::ALL
                        .into_iter()
                        .find(|x| x.name() == s)
                        .ok_or_else(|| format!("unknown scenario {s:?}"))?,
                ),
            },
            "--still-max-std-g" => {
                opts.still.max_std_g = value()?
                    .parse()
                    .map_err(|e| format!("--still-max-std-g: {e}"))?
            }
            "--json" => json = true,
            other => return Err(format!("unknown argument {other:?}")),
        }
    }
    if !variants.is_empty() {
        opts.variants = variants;
    }
    if !scenarios.is_empty() {
        opts.scenarios = scenarios;
    }
    Ok((opts, json))
}

fn line(r: &DriftSweepRun) -> String {
    let moved: Vec<String> = r
        .moved
        .iter()
        .map(|m| {
            format!(
                "{}: moved d{} flagged d{} ({} rec, since d{}, T {:.1}°)",
                m.sensor,
                m.moved_day.map_or("-".into(), |d| d.to_string()),
                m.flagged_day.map_or("-".into(), |d| d.to_string()),
                m.recordings_to_flag.map_or("-".into(), |d| d.to_string()),
                m.since_day.map_or("-".into(), |d| format!("{d:.0}")),
                m.threshold_deg,
            )
        })
        .collect();
    let last = r.stable_disagreement.last().map_or(f64::NAN, |p| p.1);
    format!(
        "{} {} seed {}: {}; false flags {:?}; stable disagreement d1 {:.2}° last {:.2}°; stable change/T max {:.2}",
        r.scenario.name(),
        r.variant.name(),
        r.seed,
        moved.join("; "),
        r.false_flags,
        r.stable_disagreement.first().map_or(f64::NAN, |p| p.1),
        last,
        r.stable_change_share,
    )
}

fn cell(d: &Distribution, digits: usize) -> String {
    let f = |v: Option<f64>| v.map_or("–".into(), |v| format!("{v:.digits$}"));
    let never = if d.missing > 0 {
        format!(", never {}", d.missing)
    } else {
        String::new()
    };
    format!(
        "{} / {} / {} / {}{never}",
        f(d.min),
        f(d.median),
        f(d.p90),
        f(d.max)
    )
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (opts, json) = match parse(&args) {
        Ok(x) => x,
        Err(e) => {
            eprintln!("drift_sweep: {e}");
            return ExitCode::from(2);
        }
    };
    let runs = match drift_sweep(&opts, |r| eprintln!("{}", line(r))) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("drift_sweep: {e}");
            return ExitCode::FAILURE;
        }
    };
    let summary = summarise_drift_sweep(&runs);
    if json {
        let doc = serde_json::json!({ "options": opts, "runs": runs, "summary": summary });
        println!(
            "{}",
            serde_json::to_string_pretty(&doc).expect("serialisable")
        );
        return ExitCode::SUCCESS;
    }
    println!("Distribution over seeds: min / median / p90 / max (\"never\": seeds not flagged)\n");
    println!(
        "| scenario | variant | seeds | module | recordings to flag | days from ≥3° to flag | stable flagged (seeds) | stable change / threshold, max per seed |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for s in &summary {
        for (name, recs, days) in &s.moved {
            println!(
                "| {} | {} | {} | {name} | {} | {} | {} ({}) | {} |",
                s.scenario.name(),
                s.variant.name(),
                s.seeds,
                cell(recs, 0),
                cell(days, 0),
                s.false_flags,
                s.seeds_with_false_flags,
                cell(&s.stable_change_share, 2),
            );
        }
    }
    println!("\nStable modules' disagreement (median over them per recording), degrees:\n");
    let days: Vec<String> = summary
        .first()
        .map(|s| {
            s.stable_disagreement
                .iter()
                .map(|(d, _)| format!("day {d}"))
                .collect()
        })
        .unwrap_or_default();
    println!("| scenario | variant | {} |", days.join(" | "));
    println!("|---|---|{}", "---|".repeat(days.len()));
    for s in &summary {
        let cells: Vec<String> = s
            .stable_disagreement
            .iter()
            .map(|(_, d)| cell(d, 2))
            .collect();
        println!(
            "| {} | {} | {} |",
            s.scenario.name(),
            s.variant.name(),
            cells.join(" | ")
        );
    }
    ExitCode::SUCCESS
}
