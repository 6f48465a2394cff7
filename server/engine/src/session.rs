//! A validated recording: what the solvers accept. Raw input (a CSV file, an
//! upload stream) becomes a [`Session`] only through [`Session::new`], which
//! checks every invariant the mathematics relies on.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::units::{SensorVector, TrunkAngles};

/// A labelled posture of the protocols (`docs/session-csv.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Posture {
    Upright,
    Flexion,
    Extension,
    Right,
    Left,
}

impl Posture {
    pub const ALL: [Posture; 5] = [
        Posture::Upright,
        Posture::Flexion,
        Posture::Extension,
        Posture::Right,
        Posture::Left,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Posture::Upright => "upright",
            Posture::Flexion => "flexion",
            Posture::Extension => "extension",
            Posture::Right => "right",
            Posture::Left => "left",
        }
    }

    /// Parses a label cell; the empty string (moving) is `Ok(None)`.
    pub fn parse_label(s: &str) -> Result<Option<Posture>, SessionError> {
        match s {
            "" => Ok(None),
            "upright" => Ok(Some(Posture::Upright)),
            "flexion" => Ok(Some(Posture::Flexion)),
            "extension" => Ok(Some(Posture::Extension)),
            "right" => Ok(Some(Posture::Right)),
            "left" => Ok(Some(Posture::Left)),
            other => Err(SessionError::UnknownLabel(other.to_string())),
        }
    }
}

/// One frame as it arrives, before validation.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub t: f64,
    pub trial: u32,
    pub label: Option<Posture>,
    /// Reference pitch in degrees, `None` where unknown.
    pub ref_pitch: Option<f64>,
    /// Reference roll in degrees, `None` where unknown.
    pub ref_roll: Option<f64>,
    /// One reading per sensor, in the session's sensor order. A missing
    /// reading (dropout) is NaN in every component.
    pub readings: Vec<Vector3<f64>>,
}

/// Why raw input is not a valid session. Frame indices are 0-based positions
/// in the input; callers that know line numbers translate them.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("a session needs at least one sensor")]
    NoSensors,
    #[error("sensor name {0:?} must match [A-Za-z0-9-]+")]
    BadSensorName(String),
    #[error("sensor {0:?} appears twice")]
    DuplicateSensor(String),
    #[error("the session has no frames")]
    Empty,
    #[error("frame {frame}: t must be a finite number, got {value}")]
    TimeNotFinite { frame: usize, value: f64 },
    #[error("frame {frame}: t = {value} goes back in time (previous frame t = {previous})")]
    TimeBackwards {
        frame: usize,
        value: f64,
        previous: f64,
    },
    #[error("frame {frame}: {field} must be a finite angle in degrees, got {value}")]
    ReferenceNotFinite {
        frame: usize,
        field: &'static str,
        value: f64,
    },
    #[error("frame {frame}: expected {expected} sensor readings, got {got}")]
    WrongSensorCount {
        frame: usize,
        expected: usize,
        got: usize,
    },
    #[error(
        "frame {frame}: sensor {sensor:?} reading must be three finite numbers (or all missing), got ({x}, {y}, {z})"
    )]
    PartialReading {
        frame: usize,
        sensor: String,
        x: f64,
        y: f64,
        z: f64,
    },
    #[error("unknown label {0:?}: expected upright, flexion, extension, right, left or empty")]
    UnknownLabel(String),
}

/// A validated session, stored column-wise.
///
/// Invariants: at least one sensor, names unique and matching `[A-Za-z0-9-]+`;
/// at least one frame; `t` finite and non-decreasing; references finite where
/// known; each reading either three finite numbers or missing (all NaN).
#[derive(Clone, Debug, PartialEq)]
pub struct Session {
    sensors: Vec<String>,
    t: Vec<f64>,
    trial: Vec<u32>,
    label: Vec<Option<Posture>>,
    ref_pitch: Vec<Option<f64>>,
    ref_roll: Vec<Option<f64>>,
    /// Row-major: frame `i`, sensor `k` at `i * sensors.len() + k`.
    readings: Vec<Vector3<f64>>,
}

pub fn is_valid_sensor_name(name: &str) -> bool {
    !name.is_empty() && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

impl Session {
    pub fn new(sensors: Vec<String>, frames: Vec<RawFrame>) -> Result<Session, SessionError> {
        if sensors.is_empty() {
            return Err(SessionError::NoSensors);
        }
        for (i, name) in sensors.iter().enumerate() {
            if !is_valid_sensor_name(name) {
                return Err(SessionError::BadSensorName(name.clone()));
            }
            if sensors[..i].contains(name) {
                return Err(SessionError::DuplicateSensor(name.clone()));
            }
        }
        if frames.is_empty() {
            return Err(SessionError::Empty);
        }
        let n = sensors.len();
        let mut s = Session {
            sensors,
            t: Vec::with_capacity(frames.len()),
            trial: Vec::with_capacity(frames.len()),
            label: Vec::with_capacity(frames.len()),
            ref_pitch: Vec::with_capacity(frames.len()),
            ref_roll: Vec::with_capacity(frames.len()),
            readings: Vec::with_capacity(frames.len() * n),
        };
        let mut previous = f64::NEG_INFINITY;
        for (i, f) in frames.into_iter().enumerate() {
            if !f.t.is_finite() {
                return Err(SessionError::TimeNotFinite {
                    frame: i,
                    value: f.t,
                });
            }
            if f.t < previous {
                return Err(SessionError::TimeBackwards {
                    frame: i,
                    value: f.t,
                    previous,
                });
            }
            previous = f.t;
            for (field, v) in [("ref_pitch", f.ref_pitch), ("ref_roll", f.ref_roll)] {
                if let Some(v) = v {
                    if !v.is_finite() {
                        return Err(SessionError::ReferenceNotFinite {
                            frame: i,
                            field,
                            value: v,
                        });
                    }
                }
            }
            if f.readings.len() != n {
                return Err(SessionError::WrongSensorCount {
                    frame: i,
                    expected: n,
                    got: f.readings.len(),
                });
            }
            for (k, r) in f.readings.iter().enumerate() {
                let finite = r.iter().filter(|v| v.is_finite()).count();
                let missing = r.iter().filter(|v| v.is_nan()).count();
                if !(finite == 3 || missing == 3) {
                    return Err(SessionError::PartialReading {
                        frame: i,
                        sensor: s.sensors[k].clone(),
                        x: r.x,
                        y: r.y,
                        z: r.z,
                    });
                }
            }
            s.t.push(f.t);
            s.trial.push(f.trial);
            s.label.push(f.label);
            s.ref_pitch.push(f.ref_pitch);
            s.ref_roll.push(f.ref_roll);
            s.readings.extend(f.readings);
        }
        Ok(s)
    }

    pub fn sensors(&self) -> &[String] {
        &self.sensors
    }
    pub fn sensor_count(&self) -> usize {
        self.sensors.len()
    }
    pub fn len(&self) -> usize {
        self.t.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
    pub fn t(&self, i: usize) -> f64 {
        self.t[i]
    }
    pub fn times(&self) -> &[f64] {
        &self.t
    }
    pub fn trial(&self, i: usize) -> u32 {
        self.trial[i]
    }
    #[cfg(test)]
    pub(crate) fn trials_column(&self) -> &[u32] {
        &self.trial
    }
    pub fn label(&self, i: usize) -> Option<Posture> {
        self.label[i]
    }
    pub fn ref_pitch(&self, i: usize) -> Option<f64> {
        self.ref_pitch[i]
    }
    pub fn ref_roll(&self, i: usize) -> Option<f64> {
        self.ref_roll[i]
    }
    /// Both reference angles, when both are known.
    pub fn reference(&self, i: usize) -> Option<TrunkAngles> {
        Some(TrunkAngles::new(self.ref_pitch[i]?, self.ref_roll[i]?))
    }
    /// Sensor `k`'s reading in frame `i`; NaN components mean missing.
    pub fn reading(&self, i: usize, k: usize) -> SensorVector {
        SensorVector(self.readings[i * self.sensors.len() + k])
    }
    /// All readings of frame `i`, in sensor order.
    pub fn frame_readings(&self, i: usize) -> &[Vector3<f64>] {
        let n = self.sensors.len();
        &self.readings[i * n..(i + 1) * n]
    }

    /// The distinct trial indices, ascending.
    pub fn trials(&self) -> Vec<u32> {
        let mut v = self.trial.clone();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Rebuilds frame `i` as raw input (for exports and re-validation).
    pub fn raw_frame(&self, i: usize) -> RawFrame {
        RawFrame {
            t: self.t[i],
            trial: self.trial[i],
            label: self.label[i],
            ref_pitch: self.ref_pitch[i],
            ref_roll: self.ref_roll[i],
            readings: self.frame_readings(i).to_vec(),
        }
    }
}

/// A set of trial indices, written like `0-4`, `5-9` or `0,2,4-6`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrialSet(Vec<u32>);

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid trial list {input:?}: {why} (expected e.g. 0-4 or 0,2,5-9)")]
pub struct TrialSetError {
    pub input: String,
    pub why: String,
}

impl TrialSet {
    pub fn new(mut trials: Vec<u32>) -> Self {
        trials.sort_unstable();
        trials.dedup();
        Self(trials)
    }

    pub fn parse(input: &str) -> Result<Self, TrialSetError> {
        let err = |why: &str| TrialSetError {
            input: input.to_string(),
            why: why.to_string(),
        };
        let mut out = Vec::new();
        for part in input.split(',').map(str::trim) {
            if part.is_empty() {
                return Err(err("empty item"));
            }
            let num = |s: &str| {
                s.trim()
                    .parse::<u32>()
                    .map_err(|_| err(&format!("{s:?} is not a trial number")))
            };
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b) = (num(a)?, num(b)?);
                    if a > b {
                        return Err(err(&format!("range {a}-{b} is reversed")));
                    }
                    if b - a > 100_000 {
                        return Err(err("range too long"));
                    }
                    out.extend(a..=b);
                }
                None => out.push(num(part)?),
            }
        }
        Ok(Self::new(out))
    }

    pub fn contains(&self, trial: u32) -> bool {
        self.0.binary_search(&trial).is_ok()
    }

    pub fn as_slice(&self) -> &[u32] {
        &self.0
    }

    /// The first half of `trials` (rounded up), the mocap training default.
    pub fn first_half(trials: &[u32]) -> Self {
        Self::new(trials[..trials.len().div_ceil(2)].to_vec())
    }

    /// The rest after [`TrialSet::first_half`], the evaluation default.
    pub fn second_half(trials: &[u32]) -> Self {
        Self::new(trials[trials.len().div_ceil(2)..].to_vec())
    }
}

impl std::fmt::Display for TrialSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Compress runs back into ranges.
        let mut first = true;
        let mut i = 0;
        while i < self.0.len() {
            let start = self.0[i];
            let mut end = start;
            while i + 1 < self.0.len() && self.0[i + 1] == end + 1 {
                i += 1;
                end += 1;
            }
            if !first {
                f.write_str(",")?;
            }
            first = false;
            if end == start {
                write!(f, "{start}")?;
            } else {
                write!(f, "{start}-{end}")?;
            }
            i += 1;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: f64) -> RawFrame {
        RawFrame {
            t,
            trial: 0,
            label: None,
            ref_pitch: None,
            ref_roll: None,
            readings: vec![Vector3::new(0.0, 0.0, 1.0)],
        }
    }

    #[test]
    fn rejects_time_going_backwards() {
        let e = Session::new(vec!["s1".into()], vec![frame(0.0), frame(0.01), frame(0.0)]);
        assert!(matches!(
            e,
            Err(SessionError::TimeBackwards { frame: 2, .. })
        ));
    }

    #[test]
    fn rejects_half_missing_reading() {
        let mut f = frame(0.0);
        f.readings[0].y = f64::NAN;
        let e = Session::new(vec!["s1".into()], vec![f]);
        assert!(matches!(
            e,
            Err(SessionError::PartialReading { frame: 0, .. })
        ));
    }

    #[test]
    fn rejects_bad_names() {
        assert_eq!(
            Session::new(vec!["a b".into()], vec![frame(0.0)]),
            Err(SessionError::BadSensorName("a b".into()))
        );
        assert_eq!(
            Session::new(vec!["a".into(), "a".into()], vec![frame(0.0)]),
            Err(SessionError::DuplicateSensor("a".into()))
        );
    }

    #[test]
    fn trial_sets_parse_and_print() {
        let s = TrialSet::parse("0-2, 5,7-8").unwrap();
        assert_eq!(s.as_slice(), &[0, 1, 2, 5, 7, 8]);
        assert_eq!(s.to_string(), "0-2,5,7-8");
        assert!(TrialSet::parse("4-2").is_err());
        assert!(TrialSet::parse("a").is_err());
        assert_eq!(
            TrialSet::first_half(&[0, 1, 2, 3, 4]).as_slice(),
            &[0, 1, 2]
        );
        assert_eq!(TrialSet::second_half(&[0, 1, 2, 3, 4]).as_slice(), &[3, 4]);
    }
}

/// Optical marker positions of one frame, millimetres, lab frame with Z up
/// (`docs/session-csv.md`). LASI/RASI are optional; without them the heading is
/// taken as lab X.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MarkerFrame {
    pub c7: Vector3<f64>,
    pub sacr: Vector3<f64>,
    pub lasi: Option<Vector3<f64>>,
    pub rasi: Option<Vector3<f64>>,
}
