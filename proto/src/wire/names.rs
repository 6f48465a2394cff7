//! Resource names (Google AIP-122), one type each: `Display` writes the
//! name, `FromStr` checks and parses it. The ids inside are what the store
//! keys on.

use std::fmt;
use std::str::FromStr;

/// A string that is not a name of the expected kind.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{name:?} is not {expected}")]
pub struct NameError {
    pub name: String,
    pub expected: &'static str,
}

/// A recipient, session or job id: letters, digits, `-` and `_`, at most 128.
fn segment_ok(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 128
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// A clinic, token or recalibration request id: letters and digits.
fn alnum_ok(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_alphanumeric())
}

fn parts(name: &str) -> Vec<&str> {
    name.split('/').collect()
}

macro_rules! name_type {
    ($(#[$doc:meta])* $ty:ident { $($field:ident : $fty:ty),* }, $expected:literal,
     $fmt:literal, |$n:ident| $parse:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Hash)]
        pub struct $ty {
            $(pub $field: $fty),*
        }

        impl $ty {
            /// What a name of this kind looks like, as errors say it.
            pub const EXPECTED: &'static str = $expected;
        }

        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                let $ty { $($field),* } = self;
                write!(f, $fmt)
            }
        }

        impl FromStr for $ty {
            type Err = NameError;

            fn from_str($n: &str) -> Result<Self, NameError> {
                let parsed: Option<$ty> = $parse;
                parsed.ok_or_else(|| NameError {
                    name: $n.to_string(),
                    expected: $expected,
                })
            }
        }
    };
}

name_type!(
    /// `recipients/{id}`.
    RecipientName { id: String },
    "a recipient name (recipients/{id})",
    "recipients/{id}",
    |name| match parts(name).as_slice() {
        ["recipients", id] if segment_ok(id) => Some(RecipientName { id: id.to_string() }),
        _ => None,
    }
);

name_type!(
    /// `recipients/{recipient}/sessions/{id}`.
    SessionName { recipient: String, id: String },
    "a session name (recipients/{id}/sessions/{id})",
    "recipients/{recipient}/sessions/{id}",
    |name| match parts(name).as_slice() {
        ["recipients", r, "sessions", s] if segment_ok(r) && segment_ok(s) => Some(SessionName {
            recipient: r.to_string(),
            id: s.to_string(),
        }),
        _ => None,
    }
);

name_type!(
    /// `recipients/{recipient}/calibrations/{version}`, version ≥ 1.
    CalibrationName { recipient: String, version: i64 },
    "a calibration name (recipients/{id}/calibrations/{version ≥ 1})",
    "recipients/{recipient}/calibrations/{version}",
    |name| match parts(name).as_slice() {
        ["recipients", r, "calibrations", v] if segment_ok(r) => v
            .parse::<i64>()
            .ok()
            .filter(|v| *v >= 1)
            .map(|version| CalibrationName {
                recipient: r.to_string(),
                version,
            }),
        _ => None,
    }
);

name_type!(
    /// `jobs/{id}`.
    JobName { id: String },
    "a job name (jobs/{id})",
    "jobs/{id}",
    |name| match parts(name).as_slice() {
        ["jobs", id] if segment_ok(id) => Some(JobName { id: id.to_string() }),
        _ => None,
    }
);

name_type!(
    /// `clinics/{id}`.
    ClinicName { id: String },
    "a clinic name (clinics/{id})",
    "clinics/{id}",
    |name| name
        .strip_prefix("clinics/")
        .filter(|id| alnum_ok(id))
        .map(|id| ClinicName { id: id.to_string() })
);

name_type!(
    /// `tokens/{id}`.
    TokenName { id: String },
    "a token name (tokens/{id})",
    "tokens/{id}",
    |name| name
        .strip_prefix("tokens/")
        .filter(|id| alnum_ok(id))
        .map(|id| TokenName { id: id.to_string() })
);

name_type!(
    /// `recipients/{recipient}/recalibrationRequests/{id}`.
    RecalibrationRequestName { recipient: String, id: String },
    "\"recipients/{id}/recalibrationRequests/{id}\"",
    "recipients/{recipient}/recalibrationRequests/{id}",
    |name| match parts(name).as_slice() {
        ["recipients", r, "recalibrationRequests", q] if segment_ok(r) && alnum_ok(q) => {
            Some(RecalibrationRequestName {
                recipient: r.to_string(),
                id: q.to_string(),
            })
        }
        _ => None,
    }
);

impl RecipientName {
    pub fn new(id: impl Into<String>) -> Self {
        RecipientName { id: id.into() }
    }
}

impl JobName {
    pub fn new(id: impl Into<String>) -> Self {
        JobName { id: id.into() }
    }
}

impl SessionName {
    /// The recipient this session belongs to.
    pub fn parent(&self) -> RecipientName {
        RecipientName::new(self.recipient.clone())
    }
}

impl CalibrationName {
    /// The recipient this version belongs to.
    pub fn parent(&self) -> RecipientName {
        RecipientName::new(self.recipient.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<N: FromStr<Err = NameError> + fmt::Display + PartialEq + fmt::Debug>(s: &str) {
        let n: N = s.parse().unwrap();
        assert_eq!(n.to_string(), s);
    }

    #[test]
    fn every_kind_round_trips() {
        round_trip::<RecipientName>("recipients/r-1_x");
        round_trip::<SessionName>("recipients/r1/sessions/s2");
        round_trip::<CalibrationName>("recipients/r1/calibrations/3");
        round_trip::<JobName>("jobs/j9");
        round_trip::<ClinicName>("clinics/c1");
        round_trip::<TokenName>("tokens/t1");
        round_trip::<RecalibrationRequestName>("recipients/r1/recalibrationRequests/q1");
    }

    #[test]
    fn malformed_names_are_refused_saying_what_was_expected() {
        let e = "recipients/".parse::<RecipientName>().unwrap_err();
        assert_eq!(
            e.to_string(),
            "\"recipients/\" is not a recipient name (recipients/{id})"
        );
        for bad in [
            "recipients/r1/calibrations/0",
            "recipients/r1/calibrations/x",
        ] {
            assert!(bad.parse::<CalibrationName>().is_err(), "{bad}");
        }
        assert!("recipients/a/b".parse::<RecipientName>().is_err());
        assert!("jobs/a/b".parse::<JobName>().is_err());
        assert!("clinics/a-b".parse::<ClinicName>().is_err());
        assert!(
            "recipients/r1/recalibrationRequests/q/1"
                .parse::<RecalibrationRequestName>()
                .is_err()
        );
        let long = format!("recipients/{}", "a".repeat(129));
        assert!(long.parse::<RecipientName>().is_err());
    }
}
