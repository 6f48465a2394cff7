//! The drift monitor's evaluation (issue 14): months of wear of many
//! simulated recipients ([`LongTermSim`]), the monitor run after every
//! recording as the service runs it, scored against the simulator's truth.
//!
//! Two scenarios per seed: the held-out one ([`Scenario::JumpAndSlow`]:
//! a 12° jump on day 57, a 0.2°/day migration whose rotation passes 3° on
//! day 39, four stable modules) and a migration about the vertical
//! ([`Scenario::Vertical`], visible only in leans). Each can be run on
//! simulator variants the detector was not tuned on ([`SweepVariant`]).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calibration::{CalibrationError, CalibrationOptions, calibrate};
use crate::drift::{
    DriftConfig, DriftError, DriftStatus, Recording, StillConfig, assess_drift, still_windows,
};
use crate::simulate::longterm::{LongTermConfig, LongTermSim, Migration, MigrationKind};
use crate::simulate::{SimConfig, SimError, TissueVariant};

const DAY_S: f64 = 86_400.0;

/// The random stream of the irregular wear schedule (past the simulator's
/// own streams, so drawing it changes no other draw).
const WEAR_SCHEDULE_STREAM: u64 = 1 << 40;

/// Rotation that a migration must pass before it counts as "moved", degrees.
pub const MOVED_DEG: f64 = 3.0;

/// Which modules move.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    /// `s5` jumps 12° on day 57 (axis mostly along y), `s3` migrates
    /// 0.2°/day about the trunk's x axis from day 24 (3° on day 39, up to
    /// 15°), the other four stay put.
    JumpAndSlow,
    /// `s2` migrates 0.2°/day about the trunk's vertical from day 24 (3° on
    /// day 39, up to 20°): upright the module reads the same, only leans
    /// show it.
    Vertical,
}

impl Scenario {
    pub const ALL: [Scenario; 2] = [Scenario::JumpAndSlow, Scenario::Vertical];

    pub fn name(self) -> &'static str {
        match self {
            Scenario::JumpAndSlow => "jump_and_slow",
            Scenario::Vertical => "vertical",
        }
    }

    fn migrations(self) -> Vec<Migration> {
        let slow = |sensor, axis, max_deg| Migration {
            sensor,
            axis,
            kind: MigrationKind::Slow {
                start_day: 24.0,
                deg_per_day: 0.2,
                max_deg,
            },
        };
        match self {
            Scenario::JumpAndSlow => vec![
                slow(2, [1.0, 0.0, 0.0], 15.0),
                Migration {
                    sensor: 4,
                    axis: [0.2, 1.0, 0.3],
                    kind: MigrationKind::Jump {
                        day: 57.0,
                        deg: 12.0,
                    },
                },
            ],
            Scenario::Vertical => vec![slow(1, [0.0, 0.0, 1.0], 20.0)],
        }
    }
}

/// The simulator the scenario runs on. `Standard` is the one the detector
/// was designed on; the others were added before any tuning and not tuned
/// on (the claims rule).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepVariant {
    /// Default realism, wear every second day.
    Standard,
    /// 1.5× the accelerometer noise (0.015 g) and 1.2° sway (at 0.02 g
    /// the still detector's 0.02 g bound finds no still windows).
    Noisy,
    /// Wear every third day.
    EveryThirdDay,
    /// Hysteresis in the tissue (a 1.5–4° play, [`TissueVariant`]).
    Hysteresis,
    /// Tissue gain that differs leaning one way or the other.
    DirectionalGain,
    /// Held out (added after the detector's second round was designed, and
    /// run only to measure it): a tissue gain that changes with the lean
    /// angle ([`TissueVariant::AngleDependentGain`]).
    AngleDependentGain,
    /// Held out likewise: wear on irregular days, 1 to 5 days apart (drawn
    /// per seed), with the standard simulator.
    IrregularWear,
}

impl SweepVariant {
    pub const ALL: [SweepVariant; 7] = [
        SweepVariant::Standard,
        SweepVariant::Noisy,
        SweepVariant::EveryThirdDay,
        SweepVariant::Hysteresis,
        SweepVariant::DirectionalGain,
        SweepVariant::AngleDependentGain,
        SweepVariant::IrregularWear,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SweepVariant::Standard => "standard",
            SweepVariant::Noisy => "noisy",
            SweepVariant::EveryThirdDay => "every_third_day",
            SweepVariant::Hysteresis => "hysteresis",
            SweepVariant::DirectionalGain => "directional_gain",
            SweepVariant::AngleDependentGain => "angle_dependent_gain",
            SweepVariant::IrregularWear => "irregular_wear",
        }
    }

    pub fn from_name(s: &str) -> Option<SweepVariant> {
        Self::ALL.into_iter().find(|v| v.name() == s)
    }

    /// The days (1..=days) the modules are worn and recorded.
    fn wear_days(self, seed: u64, days: u32) -> Vec<u32> {
        let every = |n: u32| (1..=days).filter(|d| d % n == 0).collect();
        match self {
            SweepVariant::EveryThirdDay => every(3),
            SweepVariant::IrregularWear => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(WEAR_SCHEDULE_STREAM);
                std::iter::successors(Some(rng.random_range(1..=5)), |d| {
                    Some(d + rng.random_range(1..=5))
                })
                .take_while(|&d| d <= days)
                .collect()
            }
            _ => every(2),
        }
    }

    fn base(self, seed: u64) -> SimConfig {
        let mut base = SimConfig {
            seed,
            mocap_trials: 6,
            ..SimConfig::default()
        };
        match self {
            SweepVariant::Noisy => {
                base.realism.noise_g = 0.015;
                base.realism.sway_rms_deg = 1.2;
            }
            SweepVariant::Hysteresis => base.realism.variant = TissueVariant::Hysteresis,
            SweepVariant::DirectionalGain => base.realism.variant = TissueVariant::DirectionalGain,
            SweepVariant::AngleDependentGain => {
                base.realism.variant = TissueVariant::AngleDependentGain
            }
            SweepVariant::Standard | SweepVariant::EveryThirdDay | SweepVariant::IrregularWear => {}
        }
        base
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftSweepOptions {
    /// Seeds `first_seed..first_seed + seeds`.
    pub seeds: u64,
    pub first_seed: u64,
    pub days: u32,
    pub scenarios: Vec<Scenario>,
    pub variants: Vec<SweepVariant>,
    /// The still detector's settings (the service's default unless
    /// exploring them).
    #[serde(default)]
    pub still: StillConfig,
}

impl Default for DriftSweepOptions {
    fn default() -> Self {
        DriftSweepOptions {
            seeds: 20,
            first_seed: 1,
            days: 120,
            scenarios: Scenario::ALL.to_vec(),
            variants: vec![SweepVariant::Standard],
            still: StillConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DriftSweepError {
    #[error("simulation (seed {seed}): {source}")]
    Simulate {
        seed: u64,
        #[source]
        source: SimError,
    },
    #[error("calibration (seed {seed}): {source}")]
    Calibrate {
        seed: u64,
        #[source]
        source: CalibrationError,
    },
    #[error("drift analysis (seed {seed}): {source}")]
    Drift {
        seed: u64,
        #[source]
        source: DriftError,
    },
}

/// One moved module's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MovedOutcome {
    pub sensor: String,
    /// The first day its true rotation is at least [`MOVED_DEG`].
    pub moved_day: Option<u32>,
    /// Day of the recording after which the monitor first flagged it.
    pub flagged_day: Option<u32>,
    /// Recordings from the first one on or after `moved_day` to the
    /// flagging one, counting both (1: flagged at the first recording).
    pub recordings_to_flag: Option<usize>,
    /// The flag's own estimate of when the module moved (`since`), day.
    pub since_day: Option<f64>,
    /// The module's threshold when it was flagged (or at the end), degrees.
    pub threshold_deg: f64,
}

impl MovedOutcome {
    /// `flagged_day − moved_day`.
    pub fn delay_days(&self) -> Option<i64> {
        Some(self.flagged_day? as i64 - self.moved_day? as i64)
    }
}

/// One seed of one scenario on one variant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftSweepRun {
    pub scenario: Scenario,
    pub variant: SweepVariant,
    pub seed: u64,
    pub moved: Vec<MovedOutcome>,
    /// Stable modules ever flagged (drifted or ambiguous), with the day.
    pub false_flags: Vec<(String, u32)>,
    /// Per recording: (day, median over the stable modules of their
    /// per-recording median disagreement, degrees).
    pub stable_disagreement: Vec<(u32, f64)>,
    /// Over the run, the stable modules' largest estimated rotation since
    /// the baseline as a share of their threshold (1 and the test can flag
    /// from two such recordings).
    pub stable_change_share: f64,
    pub recordings: usize,
}

fn flagged(s: DriftStatus) -> bool {
    matches!(s, DriftStatus::Drifted | DriftStatus::Ambiguous)
}

/// The simulated recipient of one seed and the days it wears the modules.
pub fn simulator(
    scenario: Scenario,
    variant: SweepVariant,
    seed: u64,
    days: u32,
) -> Result<(LongTermSim, Vec<u32>), SimError> {
    let sim = LongTermSim::new(LongTermConfig {
        base: variant.base(seed),
        days,
        wear_s: 150.0,
        goniometer_every_days: 0,
        migrations: scenario.migrations(),
    })?;
    Ok((sim, variant.wear_days(seed, days)))
}

/// One seed: calibrate on day 0, record wear every `wear_every_days`, run
/// the monitor after each recording.
pub fn run_one(
    scenario: Scenario,
    variant: SweepVariant,
    seed: u64,
    days: u32,
    still: &StillConfig,
) -> Result<DriftSweepRun, DriftSweepError> {
    let sim_err = |source| DriftSweepError::Simulate { seed, source };
    let drift_err = |source| DriftSweepError::Drift { seed, source };
    let (sim, wear_days) = simulator(scenario, variant, seed, days).map_err(sim_err)?;
    let cal = calibrate(
        &sim.initial_session().map_err(sim_err)?,
        &CalibrationOptions::default(),
    )
    .map_err(|source| DriftSweepError::Calibrate { seed, source })?;
    let names = cal.sensor_names();
    let moving: Vec<usize> = sim.config.migrations.iter().map(|m| m.sensor).collect();
    let mut recordings = Vec::with_capacity(wear_days.len());
    let mut first_flag: Vec<Option<(u32, Option<f64>)>> = vec![None; names.len()];
    let mut thresholds = vec![f64::NAN; names.len()];
    let mut stable_disagreement = Vec::new();
    let mut stable_change_share = 0.0f64;
    for &day in &wear_days {
        let w =
            still_windows(&sim.wear_session(day).map_err(sim_err)?, still).map_err(drift_err)?;
        recordings.push(Recording {
            time_s: day as f64 * DAY_S,
            windows: w,
        });
        // The monitor as the service runs it: everything since the
        // calibration, assessed after each recording.
        let a = assess_drift(&cal, &recordings, &DriftConfig::default()).map_err(drift_err)?;
        let (v, sessions) = (a.verdict, a.recordings);
        for (k, s) in v.sensors.iter().enumerate() {
            if first_flag[k].is_none() {
                thresholds[k] = s.threshold_deg;
                if flagged(s.status) {
                    first_flag[k] = Some((day, s.since_s.map(|t| t / DAY_S)));
                }
            }
            if !moving.contains(&k) {
                if let Some(c) = s.change_deg {
                    stable_change_share = stable_change_share.max(c / s.threshold_deg);
                }
            }
        }
        let mut stable: Vec<f64> = sessions
            .last()
            .map(|s| {
                s.sensors
                    .iter()
                    .enumerate()
                    .filter(|(k, _)| !moving.contains(k))
                    .filter_map(|(_, d)| d.stats.map(|st| st.median_deg))
                    .collect()
            })
            .unwrap_or_default();
        if let Some(m) = median(&mut stable) {
            stable_disagreement.push((day, m));
        }
    }
    let truth: Vec<Vec<f64>> = (0..=days).map(|d| sim.truth(d).migration_deg).collect();
    // A flag before the module had moved at all is a false flag.
    let mut false_flags: Vec<(String, u32)> = Vec::new();
    let moved = moving
        .iter()
        .map(|&k| {
            let moved_day = (1..=days).find(|&d| truth[d as usize][k] >= MOVED_DEG - 1e-9);
            let mut flag = first_flag[k];
            if let Some((f, _)) = flag {
                if truth[f as usize][k] < 0.1 {
                    false_flags.push((names[k].clone(), f));
                    flag = None;
                }
            }
            // Flagged before its rotation reached 3°: at the first recording.
            let recordings_to_flag = match (moved_day, flag) {
                (Some(m), Some((f, _))) => Some(
                    wear_days
                        .iter()
                        .filter(|&&d| d >= m && d <= f)
                        .count()
                        .max(1),
                ),
                _ => None,
            };
            MovedOutcome {
                sensor: names[k].clone(),
                moved_day,
                flagged_day: flag.map(|f| f.0),
                recordings_to_flag,
                since_day: flag.and_then(|f| f.1),
                threshold_deg: thresholds[k],
            }
        })
        .collect();
    false_flags.extend(
        first_flag
            .iter()
            .enumerate()
            .filter(|(k, _)| !moving.contains(k))
            .filter_map(|(k, f)| f.map(|(d, _)| (names[k].clone(), d))),
    );
    Ok(DriftSweepRun {
        scenario,
        variant,
        seed,
        moved,
        false_flags,
        stable_disagreement,
        stable_change_share,
        recordings: wear_days.len(),
    })
}

/// Every scenario × variant × seed, in parallel; `on_run` hears of each run
/// as it finishes (in any order).
pub fn drift_sweep(
    opts: &DriftSweepOptions,
    on_run: impl Fn(&DriftSweepRun) + Sync,
) -> Result<Vec<DriftSweepRun>, DriftSweepError> {
    let jobs: Vec<(Scenario, SweepVariant, u64)> = opts
        .scenarios
        .iter()
        .flat_map(|&s| {
            opts.variants.iter().flat_map(move |&v| {
                (opts.first_seed..opts.first_seed + opts.seeds).map(move |seed| (s, v, seed))
            })
        })
        .collect();
    let mut runs = jobs
        .par_iter()
        .map(|&(s, v, seed)| {
            let r = run_one(s, v, seed, opts.days, &opts.still)?;
            on_run(&r);
            Ok(r)
        })
        .collect::<Result<Vec<_>, DriftSweepError>>()?;
    runs.sort_by_key(|r| (r.scenario as u8, r.variant as u8, r.seed));
    Ok(runs)
}

fn median(v: &mut [f64]) -> Option<f64> {
    quantile(v, 0.5)
}

/// The `q` quantile by linear interpolation (sorts `v`).
pub fn quantile(v: &mut [f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let x = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (x - lo as f64))
}

/// A distribution over seeds: min, median, 90th percentile, max, and how
/// many seeds had no value (e.g. never flagged).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Distribution {
    pub n: usize,
    pub missing: usize,
    pub min: Option<f64>,
    pub median: Option<f64>,
    pub p90: Option<f64>,
    pub max: Option<f64>,
}

impl Distribution {
    pub fn of(values: impl IntoIterator<Item = Option<f64>>) -> Distribution {
        let all: Vec<Option<f64>> = values.into_iter().collect();
        let mut v: Vec<f64> = all.iter().flatten().copied().collect();
        Distribution {
            n: all.len(),
            missing: all.len() - v.len(),
            min: quantile(&mut v, 0.0),
            median: quantile(&mut v, 0.5),
            p90: quantile(&mut v, 0.9),
            max: quantile(&mut v, 1.0),
        }
    }
}

/// One scenario × variant over its seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftSweepSummary {
    pub scenario: Scenario,
    pub variant: SweepVariant,
    pub seeds: usize,
    /// Per moved module (by name): recordings from the move to the flag,
    /// and days from the move (≥ 3°) to the flag.
    pub moved: Vec<(String, Distribution, Distribution)>,
    /// Stable modules flagged, summed over the seeds, and the seeds with any.
    pub false_flags: usize,
    pub seeds_with_false_flags: usize,
    /// The stable modules' disagreement at these days (the recording
    /// nearest each), over the seeds.
    pub stable_disagreement: Vec<(u32, Distribution)>,
    /// [`DriftSweepRun::stable_change_share`] over the seeds.
    pub stable_change_share: Distribution,
}

/// Days at which the stable modules' disagreement is summarised.
pub const SUMMARY_DAYS: [u32; 5] = [10, 40, 60, 90, 120];

pub fn summarise_drift_sweep(runs: &[DriftSweepRun]) -> Vec<DriftSweepSummary> {
    let mut out = Vec::new();
    for scenario in Scenario::ALL {
        for variant in SweepVariant::ALL {
            let sel: Vec<&DriftSweepRun> = runs
                .iter()
                .filter(|r| r.scenario == scenario && r.variant == variant)
                .collect();
            let Some(first) = sel.first() else {
                continue;
            };
            let moved = first
                .moved
                .iter()
                .map(|m| {
                    let of = |f: &dyn Fn(&MovedOutcome) -> Option<f64>| {
                        Distribution::of(
                            sel.iter()
                                .map(|r| r.moved.iter().find(|o| o.sensor == m.sensor).and_then(f)),
                        )
                    };
                    (
                        m.sensor.clone(),
                        of(&|o| o.recordings_to_flag.map(|n| n as f64)),
                        of(&|o| o.delay_days().map(|d| d as f64)),
                    )
                })
                .collect();
            let nearest = |r: &DriftSweepRun, day: u32| {
                r.stable_disagreement
                    .iter()
                    .min_by_key(|(d, _)| d.abs_diff(day))
                    .map(|p| p.1)
            };
            out.push(DriftSweepSummary {
                scenario,
                variant,
                seeds: sel.len(),
                moved,
                false_flags: sel.iter().map(|r| r.false_flags.len()).sum(),
                seeds_with_false_flags: sel.iter().filter(|r| !r.false_flags.is_empty()).count(),
                stable_disagreement: SUMMARY_DAYS
                    .iter()
                    .map(|&d| (d, Distribution::of(sel.iter().map(|r| nearest(r, d)))))
                    .collect(),
                stable_change_share: Distribution::of(
                    sel.iter().map(|r| Some(r.stable_change_share)),
                ),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_distributions_count_what_is_missing() {
        let d = Distribution::of([Some(1.0), None, Some(3.0), Some(2.0)]);
        assert_eq!((d.n, d.missing), (4, 1));
        assert_eq!((d.min, d.median, d.max), (Some(1.0), Some(2.0), Some(3.0)));
        assert_eq!(quantile(&mut [0.0, 10.0], 0.9), Some(9.0));
        assert_eq!(Distribution::of([None]).median, None);
    }

    #[test]
    fn the_irregular_schedule_is_per_seed_and_1_to_5_days_apart() {
        let a = SweepVariant::IrregularWear.wear_days(3, 120);
        assert_eq!(a, SweepVariant::IrregularWear.wear_days(3, 120));
        assert_ne!(a, SweepVariant::IrregularWear.wear_days(4, 120));
        assert!((1..=5).contains(&a[0]) && *a.last().unwrap() <= 120);
        assert!(
            a.windows(2).all(|w| (1..=5).contains(&(w[1] - w[0]))),
            "{a:?}"
        );
        assert_eq!(SweepVariant::Standard.wear_days(3, 7), vec![2, 4, 6]);
    }
}
