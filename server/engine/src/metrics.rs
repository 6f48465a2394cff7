//! RMSE and Pearson's r (paper §2.5; `docs/session-csv.md`, Metrics).

use serde::{Deserialize, Serialize};

/// One axis' agreement with the reference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metric {
    /// `NaN` (serialised as null) when there was nothing to score, e.g. a
    /// sensor a re-weighted calibration leaves out.
    #[serde(with = "nan_as_null")]
    pub rmse_deg: f64,
    /// Pearson's r; `NaN` (serialised as null) when either series is constant.
    #[serde(with = "nan_as_null")]
    pub r: f64,
}

/// Pitch and roll metrics.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisMetrics {
    pub pitch: Metric,
    pub roll: Metric,
}

/// Streaming accumulator of (estimate, reference) pairs, in degrees.
#[derive(Clone, Copy, Debug, Default)]
pub struct MetricAccumulator {
    n: usize,
    sum_e: f64,
    sum_r: f64,
    sum_ee: f64,
    sum_rr: f64,
    sum_er: f64,
    sum_sq_err: f64,
}

impl MetricAccumulator {
    pub fn push(&mut self, estimate: f64, reference: f64) {
        self.n += 1;
        self.sum_e += estimate;
        self.sum_r += reference;
        self.sum_ee += estimate * estimate;
        self.sum_rr += reference * reference;
        self.sum_er += estimate * reference;
        let d = estimate - reference;
        self.sum_sq_err += d * d;
    }

    /// `None` when no pair was pushed.
    pub fn finish(&self) -> Option<Metric> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        let cov = self.sum_er - self.sum_e * self.sum_r / n;
        let ve = self.sum_ee - self.sum_e * self.sum_e / n;
        let vr = self.sum_rr - self.sum_r * self.sum_r / n;
        let r = if ve > 0.0 && vr > 0.0 {
            (cov / (ve * vr).sqrt()).clamp(-1.0, 1.0)
        } else {
            f64::NAN
        };
        Some(Metric {
            rmse_deg: (self.sum_sq_err / n).sqrt(),
            r,
        })
    }
}

mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// RMSE and r of two equally long series.
    fn metric(estimates: &[f64], references: &[f64]) -> Option<Metric> {
        let mut acc = MetricAccumulator::default();
        for (&e, &r) in estimates.iter().zip(references) {
            acc.push(e, r);
        }
        acc.finish()
    }

    #[test]
    fn known_values() {
        let m = metric(&[1.0, 2.0, 3.0, 4.0], &[1.0, 2.0, 3.0, 6.0]).unwrap();
        assert_relative_eq!(m.rmse_deg, 1.0, epsilon = 1e-12);
        // Pearson r of (1,2,3,4) and (1,2,3,6), computed independently.
        assert_relative_eq!(m.r, 0.956_182_887_467_514_9, epsilon = 1e-12);
        assert!(metric(&[], &[]).is_none());
        assert!(metric(&[1.0, 1.0], &[1.0, 2.0]).unwrap().r.is_nan());
    }

    #[test]
    fn nan_r_serialises_as_null() {
        let m = Metric {
            rmse_deg: 1.0,
            r: f64::NAN,
        };
        let s = serde_json::to_string(&m).unwrap();
        assert_eq!(s, r#"{"rmse_deg":1.0,"r":null}"#);
        let back: Metric = serde_json::from_str(&s).unwrap();
        assert!(back.r.is_nan());
    }
}
