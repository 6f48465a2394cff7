//! What a job does, as stored in `jobs.spec_json` (and copied into the
//! calibration it makes): checked and parsed by the api layer before it is
//! queued, so a job reads typed values and parses nothing.

use serde::{Deserialize, Serialize};

use trunkcal_engine::calibration::{CalibrationOptions, DEFAULT_HOLD_SECONDS, Method};
use trunkcal_engine::fit::Solver;
use trunkcal_engine::session::TrialSet;

/// What a calibration job fits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct JobSpec {
    pub(crate) training_session: String,
    #[serde(default, with = "trials_text")]
    pub(crate) training_trials: Option<TrialSet>,
    pub(crate) test_session: Option<String>,
    #[serde(default, with = "trials_text")]
    pub(crate) test_trials: Option<TrialSet>,
    pub(crate) method: Method,
    pub(crate) solver: Solver,
    pub(crate) hold_seconds: f64,
    /// Set for a version derived from another without a new fit
    /// (DriftService.ReweightCalibration); the other fields are then copied
    /// from the source version's spec.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) reweight: Option<Reweight>,
    /// Set for a version merged from two without a new rotation fit
    /// (DriftService.RefitMovedSensors); the other fields are then copied
    /// from the candidate version's spec (its training session refits the
    /// fusion).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) merge: Option<RotationMerge>,
    /// Goniometer fits queued since `CalibrationSpec.lean_on` existed: what
    /// the fit leans on, resolved when it was queued so that a retry after
    /// a crash leans on the same version. Absent: nothing (older specs and
    /// motion-capture fits).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) lean_on: Option<LeanOn>,
}

/// What a goniometer fit leans on (docs/accuracy.md, section 7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "snake_case")]
pub(crate) enum LeanOn {
    /// The default: the recipient's newest usable motion-capture version
    /// with the session's sensors, as it was when the job was queued.
    Newest { version: i64 },
    /// The version the caller named.
    Named { version: i64 },
    /// The caller opted out.
    Nothing,
    /// The default found no version to lean on; `why` says so.
    NoneAvailable { why: String },
}

impl LeanOn {
    /// The version leaned on, if any.
    pub(crate) fn version(&self) -> Option<i64> {
        match self {
            LeanOn::Newest { version } | LeanOn::Named { version } => Some(*version),
            LeanOn::Nothing | LeanOn::NoneAvailable { .. } => None,
        }
    }

    /// How the version was chosen, or why there is none (the API's
    /// `OwnPriorUse.reason`).
    pub(crate) fn reason(&self) -> String {
        match self {
            LeanOn::Newest { .. } => "newest motion-capture version".into(),
            LeanOn::Named { .. } => "named".into(),
            LeanOn::Nothing => "opted out".into(),
            LeanOn::NoneAvailable { why } => why.clone(),
        }
    }
}

/// A version with `sensors`' rotations from `candidate_version` and every
/// other rotation, and the fusion, from `base_version`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct RotationMerge {
    pub(crate) base_version: i64,
    pub(crate) candidate_version: i64,
    pub(crate) sensors: Vec<String>,
}

/// A version re-weighted from `from_version` without the `exclude` sensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Reweight {
    pub(crate) from_version: i64,
    pub(crate) exclude: Vec<String>,
}

impl JobSpec {
    /// The engine's options for this spec's fit.
    pub(crate) fn options(&self, created_at: String) -> CalibrationOptions {
        CalibrationOptions {
            method: self.method,
            solver: self.solver,
            trials: self.training_trials.clone(),
            hold_seconds: if self.hold_seconds > 0.0 {
                self.hold_seconds
            } else {
                DEFAULT_HOLD_SECONDS
            },
            created_at,
            ..CalibrationOptions::default()
        }
    }
}

/// A trial selection is stored as its canonical text (`0-4,7`): what specs
/// stored before it was typed hold too (a trial list as given, e.g.
/// `"0-4"`), so both old specs and older servers read it. A list of trial
/// numbers (the engine's own encoding) is read as well.
mod trials_text {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};
    use trunkcal_engine::session::TrialSet;

    pub(super) fn serialize<S: Serializer>(
        trials: &Option<TrialSet>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        match trials {
            Some(t) => s.serialize_some(&t.to_string()),
            None => s.serialize_none(),
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Stored {
        Text(String),
        List(Vec<u32>),
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<TrialSet>, D::Error> {
        Option::<Stored>::deserialize(d)?
            .map(|stored| match stored {
                Stored::Text(t) => TrialSet::parse(&t).map_err(D::Error::custom),
                Stored::List(l) => Ok(TrialSet::new(l)),
            })
            .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spec as the server stored it before trial selections were typed
    /// (`Option<String>`: the trial list as the caller wrote it).
    const OLD_SPEC: &str = r#"{"training_session":"5b1c","training_trials":"0-2, 5","test_session":"9e0f","test_trials":"5-9","method":"mocap","solver":{"kind":"paper","starts":50,"seed":1},"hold_seconds":2.5}"#;

    #[test]
    fn a_spec_stored_before_trials_were_typed_still_reads() {
        let spec: JobSpec = serde_json::from_str(OLD_SPEC).unwrap();
        assert_eq!(spec.training_trials, Some(TrialSet::new(vec![0, 1, 2, 5])));
        assert_eq!(spec.test_trials, Some(TrialSet::parse("5-9").unwrap()));
        assert_eq!(
            spec.solver,
            Solver::Paper {
                starts: 50,
                seed: 1
            }
        );
        assert_eq!((spec.reweight, spec.merge), (None, None));
        assert_eq!(spec.lean_on, None);
        let none: JobSpec = serde_json::from_str(
            r#"{"training_session":"s","training_trials":null,"test_session":null,"test_trials":null,"method":"goniometer","solver":{"kind":"exact"},"hold_seconds":2.5}"#,
        )
        .unwrap();
        assert_eq!((none.training_trials, none.test_trials), (None, None));
    }

    #[test]
    fn trials_are_written_as_canonical_text_and_read_back() {
        let mut spec: JobSpec = serde_json::from_str(OLD_SPEC).unwrap();
        let json = serde_json::to_value(&spec).unwrap();
        assert_eq!(json["training_trials"], "0-2,5");
        assert_eq!(json["test_trials"], "5-9");
        let back: JobSpec = serde_json::from_value(json).unwrap();
        assert_eq!(back, spec);

        spec.test_trials = None;
        let json = serde_json::to_value(&spec).unwrap();
        assert!(json["test_trials"].is_null(), "{json}");
        let listed = OLD_SPEC.replace(r#""0-2, 5""#, "[5,0,1,2]");
        let listed: JobSpec = serde_json::from_str(&listed).unwrap();
        assert_eq!(
            listed.training_trials,
            Some(TrialSet::new(vec![0, 1, 2, 5]))
        );
    }

    #[test]
    fn what_a_fit_leans_on_is_stored_tagged_and_read_back() {
        let mut spec: JobSpec = serde_json::from_str(OLD_SPEC).unwrap();
        for (lean, json) in [
            (
                LeanOn::Newest { version: 3 },
                r#"{"source":"newest","version":3}"#,
            ),
            (
                LeanOn::Named { version: 2 },
                r#"{"source":"named","version":2}"#,
            ),
            (LeanOn::Nothing, r#"{"source":"nothing"}"#),
            (
                LeanOn::NoneAvailable { why: "none".into() },
                r#"{"source":"none_available","why":"none"}"#,
            ),
        ] {
            spec.lean_on = Some(lean.clone());
            let stored = serde_json::to_value(&spec).unwrap();
            assert_eq!(stored["lean_on"].to_string(), json);
            let back: JobSpec = serde_json::from_value(stored).unwrap();
            assert_eq!(back.lean_on, Some(lean));
        }
    }

    #[test]
    fn an_unreadable_trial_list_is_an_unreadable_spec() {
        let bad = OLD_SPEC.replace(r#""0-2, 5""#, r#""4-x""#);
        let e = serde_json::from_str::<JobSpec>(&bad).unwrap_err();
        assert!(e.to_string().contains("4-x"), "{e}");
    }
}
