//! Step 1: still windows, summarised as they stream past ([`StillDetector`]);
//! their summaries are all drift analysis keeps of raw data.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::error::DriftError;
use crate::session::Session;

/// What counts as still.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StillConfig {
    /// A window spans this long from its first to its last frame, s.
    pub window_s: f64,
    /// Largest per-axis standard deviation of any summarised sensor's
    /// `block_s` means, g: motion, not the sensor's white noise.
    pub max_std_g: f64,
    /// Stillness is judged on means over consecutive blocks of this length,
    /// s: averaging a block's frames divides white noise by √frames (10 at
    /// 100 Hz: 0.015 g → 0.005 g) and leaves a movement of the trunk as it
    /// is. Judged on single frames, a noisier module or a quietly swaying
    /// recipient had no still windows at all.
    pub block_s: f64,
    /// Largest `| |mean| − 1 g |` of any summarised sensor, g. Checked on the
    /// window mean, not per frame, and looser than the std bound because
    /// uncalibrated bias and scale errors shift |a| by a few percent; it
    /// rejects sustained non-gravity acceleration (a car, a lift).
    pub max_norm_dev_g: f64,
    /// Fewest frames in a window, and in a sensor's summary.
    pub min_frames: usize,
    /// A gap between frames longer than this restarts the window, s.
    pub max_gap_s: f64,
}

impl Default for StillConfig {
    fn default() -> Self {
        StillConfig {
            window_s: 2.0,
            // ≈ 1.7° of tilt within the window: quiet sitting sway (0.7–1.2°
            // RMS in the simulator) passes, a movement of 10°/s does not.
            max_std_g: 0.03,
            block_s: 0.1,
            max_norm_dev_g: 0.1,
            min_frames: 20,
            max_gap_s: 0.25,
        }
    }
}

impl StillConfig {
    pub fn validate(&self) -> Result<(), DriftError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.window_s)
            || !positive(self.max_std_g)
            || !positive(self.max_norm_dev_g)
            || !positive(self.max_gap_s)
            || !positive(self.block_s)
        {
            return Err(DriftError::BadConfig(
                "window_s, max_std_g, block_s, max_norm_dev_g and max_gap_s must be positive"
                    .into(),
            ));
        }
        if self.block_s > self.window_s / 4.0 {
            return Err(DriftError::BadConfig(
                "block_s must be at most a quarter of window_s".into(),
            ));
        }
        if self.min_frames < 2 {
            return Err(DriftError::BadConfig(
                "min_frames must be at least 2".into(),
            ));
        }
        Ok(())
    }
}

/// One sensor's part of a still window.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorStill {
    /// Mean raw reading, sensor frame, g.
    pub mean_g: [f64; 3],
    /// RMS over the axes of the per-axis standard deviation, g.
    pub spread_g: f64,
    /// Frames in which the sensor was present.
    pub frames: usize,
}

/// A still window's summary: all that drift analysis keeps of raw data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StillWindow {
    /// Seconds, in the time base of the frames pushed (session time).
    pub start_t: f64,
    pub end_t: f64,
    pub frames: usize,
    /// Per sensor in the recipient's sensor order; `None` when the sensor was
    /// absent (present in fewer than half the frames, or `min_frames`).
    pub sensors: Vec<Option<SensorStill>>,
}

impl StillWindow {
    /// Sensor `k`'s mean reading, if present.
    pub(super) fn mean(&self, k: usize) -> Option<Vector3<f64>> {
        self.sensors
            .get(k)
            .copied()
            .flatten()
            .map(|s| Vector3::from(s.mean_g))
    }
}

/// Welford's running mean and sum of squared deviations, per axis.
#[derive(Clone, Copy, Debug, Default)]
struct Welford {
    n: usize,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

impl Welford {
    fn push(&mut self, x: &Vector3<f64>) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(x - self.mean));
    }

    /// Population variance per axis.
    fn var(&self) -> Vector3<f64> {
        if self.n == 0 {
            Vector3::zeros()
        } else {
            self.m2 / self.n as f64
        }
    }

    fn max_std(&self) -> f64 {
        self.var().max().max(0.0).sqrt()
    }
}

/// One sensor's frames of the open block, and the Welford of its block means.
#[derive(Clone, Copy, Debug, Default)]
struct Motion {
    sum: Vector3<f64>,
    n: usize,
    blocks: Welford,
}

impl Motion {
    fn flush(&mut self) {
        if self.n > 0 {
            self.blocks.push(&(self.sum / self.n as f64));
        }
        self.sum = Vector3::zeros();
        self.n = 0;
    }
}

/// Incremental still-window detector: push frames one at a time.
///
/// A window opens at a frame and closes when it spans `window_s`; it is
/// emitted if every summarised sensor's per-axis std of its `block_s`
/// means is ≤ `max_std_g` and
/// its mean's length within `max_norm_dev_g` of 1 g. Windows never overlap.
/// A window that breaks the criteria (checked as frames arrive, once a
/// sensor has a few frames, and again at the close) is dropped and the
/// detector restarts at the current frame.
#[derive(Clone, Debug)]
pub struct StillDetector {
    cfg: StillConfig,
    start_t: f64,
    last_t: f64,
    frames: usize,
    acc: Vec<Welford>,
    motion: Vec<Motion>,
    block_start_t: f64,
}

/// Blocks a sensor needs before its running std of block means may end a
/// window early (a std from 2–3 samples exceeds twice its true value too
/// often).
const EARLY_CHECK_BLOCKS: usize = 4;

impl StillDetector {
    pub fn new(sensors: usize, cfg: StillConfig) -> Result<Self, DriftError> {
        cfg.validate()?;
        Ok(StillDetector {
            cfg,
            start_t: f64::NAN,
            last_t: f64::NAN,
            frames: 0,
            acc: vec![Welford::default(); sensors],
            motion: vec![Motion::default(); sensors],
            block_start_t: f64::NAN,
        })
    }

    fn restart(&mut self) {
        self.frames = 0;
        self.acc.iter_mut().for_each(|a| *a = Welford::default());
        self.motion.iter_mut().for_each(|m| *m = Motion::default());
    }

    /// A sensor's motion so far: the largest per-axis std of its block
    /// means, with the open block when `open` (at the close).
    fn motion_std(m: &Motion, open: bool) -> f64 {
        let mut m = *m;
        if open {
            m.flush();
        }
        m.blocks.max_std()
    }

    /// Feeds one frame; readings in g, `None` (or non-finite) = missing.
    pub fn push(
        &mut self,
        t: f64,
        readings: &[Option<Vector3<f64>>],
    ) -> Result<Option<StillWindow>, DriftError> {
        self.push_iter(t, readings.len(), readings.iter().copied())
    }

    /// [`StillDetector::push`] with the session convention: a missing reading
    /// is NaN.
    pub(super) fn push_nan(
        &mut self,
        t: f64,
        readings: &[Vector3<f64>],
    ) -> Result<Option<StillWindow>, DriftError> {
        self.push_iter(t, readings.len(), readings.iter().map(|r| Some(*r)))
    }

    fn push_iter(
        &mut self,
        t: f64,
        count: usize,
        readings: impl Iterator<Item = Option<Vector3<f64>>>,
    ) -> Result<Option<StillWindow>, DriftError> {
        if count != self.acc.len() {
            return Err(DriftError::WrongSensorCount {
                expected: self.acc.len(),
                got: count,
            });
        }
        if !t.is_finite() {
            self.restart();
            return Ok(None);
        }
        // A gap or a step back in time breaks contiguity.
        if self.frames > 0 && !(t >= self.last_t && t - self.last_t <= self.cfg.max_gap_s) {
            self.restart();
        }
        // Would this frame close the window? Then emit first and let the
        // frame open the next one, so windows never share a frame.
        if self.frames > 0 && t - self.start_t > self.cfg.window_s {
            let out = self.close();
            self.restart();
            self.add(t, readings);
            return Ok(out);
        }
        self.add(t, readings);
        if self.motion.iter().any(|m| {
            m.blocks.n >= EARLY_CHECK_BLOCKS && Self::motion_std(m, false) > self.cfg.max_std_g
        }) {
            // Moving: start again from this frame on.
            self.restart();
        }
        Ok(None)
    }

    fn add(&mut self, t: f64, readings: impl Iterator<Item = Option<Vector3<f64>>>) {
        if self.frames == 0 {
            self.start_t = t;
            self.block_start_t = t;
        } else if t - self.block_start_t >= self.cfg.block_s * (1.0 - 1e-9) {
            self.motion.iter_mut().for_each(Motion::flush);
            self.block_start_t = t;
        }
        self.frames += 1;
        self.last_t = t;
        for ((acc, m), r) in self.acc.iter_mut().zip(&mut self.motion).zip(readings) {
            if let Some(r) = r.filter(|r| r.iter().all(|v| v.is_finite())) {
                acc.push(&r);
                m.sum += r;
                m.n += 1;
            }
        }
    }

    /// Ends the stream: the open window is emitted if it already spans
    /// `window_s` (a shorter tail is dropped).
    pub fn finish(&mut self) -> Option<StillWindow> {
        let out =
            if self.frames > 0 && self.last_t - self.start_t >= self.cfg.window_s * (1.0 - 1e-9) {
                self.close()
            } else {
                None
            };
        self.restart();
        out
    }

    /// The summary of the open window if it meets the criteria.
    fn close(&self) -> Option<StillWindow> {
        let cfg = &self.cfg;
        if self.frames < cfg.min_frames {
            return None;
        }
        let need = cfg.min_frames.max(self.frames.div_ceil(2));
        let mut sensors = Vec::with_capacity(self.acc.len());
        for (a, m) in self.acc.iter().zip(&self.motion) {
            if a.n < need {
                sensors.push(None);
                continue;
            }
            if Self::motion_std(m, true) > cfg.max_std_g
                || (a.mean.norm() - 1.0).abs() > cfg.max_norm_dev_g
            {
                return None;
            }
            sensors.push(Some(SensorStill {
                mean_g: a.mean.into(),
                spread_g: (a.var().sum() / 3.0).max(0.0).sqrt(),
                frames: a.n,
            }));
        }
        if sensors.iter().all(Option::is_none) {
            return None;
        }
        Some(StillWindow {
            start_t: self.start_t,
            end_t: self.last_t,
            frames: self.frames,
            sensors,
        })
    }
}

/// The still windows of an uploaded (wear) session, in time order.
pub fn still_windows(session: &Session, cfg: &StillConfig) -> Result<Vec<StillWindow>, DriftError> {
    let mut det = StillDetector::new(session.sensor_count(), *cfg)?;
    let mut out = Vec::new();
    for i in 0..session.len() {
        if let Some(w) = det.push_nan(session.t(i), session.frame_readings(i))? {
            out.push(w);
        }
    }
    out.extend(det.finish());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::RawFrame;
    use crate::simulate::{SimConfig, simulate};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn frames(sensors: usize, rows: impl IntoIterator<Item = (f64, Vec<Vector3<f64>>)>) -> Session {
        let frames = rows
            .into_iter()
            .map(|(t, readings)| RawFrame {
                t,
                trial: 0,
                label: None,
                ref_pitch: None,
                ref_roll: None,
                readings,
            })
            .collect();
        Session::new((1..=sensors).map(|k| format!("s{k}")).collect(), frames).unwrap()
    }

    #[test]
    fn detector_summaries_match_a_direct_computation() {
        // 10 s still at 100 Hz, noise 0.005 g; sensor 2 absent throughout,
        // sensor 3 missing in a few frames.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let g = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.6, 0.0, 0.8),
            Vector3::new(0.0, -1.0, 0.0),
        ];
        let nan = Vector3::repeat(f64::NAN);
        let rows: Vec<(f64, Vec<Vector3<f64>>)> = (0..1000)
            .map(|i| {
                let mut r: Vec<Vector3<f64>> = g
                    .iter()
                    .map(|v| v + Vector3::from_fn(|_, _| rng.random_range(-0.01..0.01)))
                    .collect();
                r.insert(1, nan);
                if i % 17 == 3 {
                    r[3] = nan;
                }
                (i as f64 * 0.01, r)
            })
            .collect();
        let s = frames(4, rows.clone());
        let w = still_windows(&s, &StillConfig::default()).unwrap();
        // Windows span 2 s (201 frames) and do not overlap: 4 full ones in 10 s.
        assert_eq!(w.len(), 4, "{w:?}");
        for (a, b) in w.iter().zip(w.iter().skip(1)) {
            assert!(b.start_t > a.end_t);
        }
        for win in &w {
            assert!((win.end_t - win.start_t - 2.0).abs() < 0.011);
            assert!(win.sensors[1].is_none());
            for k in [0usize, 2, 3] {
                let present: Vec<Vector3<f64>> = rows
                    .iter()
                    .filter(|(t, _)| *t >= win.start_t && *t <= win.end_t)
                    .map(|(_, r)| r[k])
                    .filter(|v| v.x.is_finite())
                    .collect();
                let n = present.len() as f64;
                let mean = present.iter().sum::<Vector3<f64>>() / n;
                let var = present
                    .iter()
                    .map(|v| (v - mean).component_mul(&(v - mean)))
                    .sum::<Vector3<f64>>()
                    / n;
                let st = win.sensors[k].unwrap();
                assert_eq!(st.frames, present.len());
                assert!((Vector3::from(st.mean_g) - mean).norm() < 1e-12);
                assert!((st.spread_g - (var.sum() / 3.0).sqrt()).abs() < 1e-12);
            }
        }
        // JSON round trip (what the store keeps).
        let back: Vec<StillWindow> =
            serde_json::from_str(&serde_json::to_string(&w).unwrap()).unwrap();
        assert_eq!(back, w);
    }

    /// 10 s at 100 Hz of one sensor at `dir`, turning about y at `deg_per_s`,
    /// with uniform noise of ±`noise_g` per axis.
    fn turning(seed: u64, dir: Vector3<f64>, deg_per_s: f64, noise_g: f64) -> Session {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rows: Vec<(f64, Vec<Vector3<f64>>)> = (0..1000)
            .map(|i| {
                let t = i as f64 * 0.01;
                let turn = nalgebra::Rotation3::from_axis_angle(
                    &Vector3::y_axis(),
                    (deg_per_s * t).to_radians(),
                );
                let noise = Vector3::from_fn(|_, _| rng.random_range(-noise_g..=noise_g));
                (t, vec![turn * dir.normalize() + noise])
            })
            .collect();
        frames(1, rows)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// The sensor's white noise does not decide stillness, motion does:
        /// a still sensor with noise well above `max_std_g` per frame (std up
        /// to 0.029 g) gives every window, its mean within the noise's reach;
        /// one turning at 10–60°/s gives none, noise or not.
        #[test]
        fn noise_does_not_decide_stillness_motion_does(
            seed in 0u64..1000, x in -0.5f64..0.5, y in -0.5f64..0.5,
            noise in 0.0f64..0.05, rate in 10.0f64..60.0,
        ) {
            let dir = Vector3::new(x, y, 1.0);
            let w = still_windows(&turning(seed, dir, 0.0, noise), &StillConfig::default()).unwrap();
            proptest::prop_assert_eq!(w.len(), 4);
            for win in &w {
                let m = Vector3::from(win.sensors[0].unwrap().mean_g);
                proptest::prop_assert!((m - dir.normalize()).norm() < 0.01, "{m:?}");
            }
            let moving = turning(seed, dir, rate, noise);
            proptest::prop_assert!(
                still_windows(&moving, &StillConfig::default()).unwrap().is_empty()
            );
        }
    }

    #[test]
    fn detector_rejects_motion_and_finds_holds() {
        // A sensor turning at 20°/s is never still.
        let rows = (0..1000).map(|i| {
            let a = (20.0 * i as f64 * 0.01_f64).to_radians();
            (i as f64 * 0.01, vec![Vector3::new(a.sin(), 0.0, a.cos())])
        });
        assert!(
            still_windows(&frames(1, rows), &StillConfig::default())
                .unwrap()
                .is_empty()
        );
        // A goniometer session (realistic): windows lie inside the holds.
        let sim = simulate(&SimConfig {
            seed: 3,
            ..SimConfig::default()
        })
        .unwrap();
        let w = still_windows(&sim.goniometer, &StillConfig::default()).unwrap();
        assert!(w.len() >= 8, "{} windows", w.len());
        for win in &w {
            let inside = sim
                .truth
                .goniometer_holds
                .iter()
                .any(|h| win.start_t >= h.start_s - 0.3 && win.end_t <= h.end_s + 0.3);
            assert!(
                inside,
                "window {}–{} s overlaps a transition",
                win.start_t, win.end_t
            );
        }
    }
}
