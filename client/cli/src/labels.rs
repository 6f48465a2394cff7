//! The names the CLI prints for the API's enums (in tables and `--json`).

use trunkcal::pb;

/// `mocap`, `goniometer`, `wear`.
pub(crate) fn session_kind_name(k: pb::SessionKind) -> &'static str {
    match k {
        pb::SessionKind::Unspecified => "unspecified",
        pb::SessionKind::Mocap => "mocap",
        pb::SessionKind::Goniometer => "goniometer",
        pb::SessionKind::Wear => "wear",
    }
}

/// `weighted`, `townsend`, `gain` (`default` when unspecified).
pub(crate) fn fusion_name(f: pb::Fusion) -> &'static str {
    match f {
        pb::Fusion::Unspecified => "default",
        pb::Fusion::Weighted => "weighted",
        pb::Fusion::Townsend => "townsend",
        pb::Fusion::Gain => "gain",
    }
}

pub(crate) fn method_name(m: pb::CalibrationMethod) -> &'static str {
    match m {
        pb::CalibrationMethod::Unspecified => "unspecified",
        pb::CalibrationMethod::Mocap => "mocap",
        pb::CalibrationMethod::Goniometer => "goniometer",
    }
}

pub(crate) fn solver_name(s: pb::Solver) -> &'static str {
    match s {
        pb::Solver::Unspecified | pb::Solver::Exact => "exact",
        pb::Solver::Paper => "paper",
    }
}

pub(crate) fn job_state_name(s: pb::JobState) -> &'static str {
    match s {
        pb::JobState::Unspecified => "unspecified",
        pb::JobState::Queued => "queued",
        pb::JobState::Running => "running",
        pb::JobState::Succeeded => "succeeded",
        pb::JobState::Failed => "failed",
        pb::JobState::Cancelled => "cancelled",
    }
}

pub(crate) fn drift_state_name(s: pb::DriftState) -> &'static str {
    match s {
        pb::DriftState::Unspecified => "unspecified",
        pb::DriftState::InsufficientData => "insufficient data",
        pb::DriftState::Stable => "stable",
        pb::DriftState::Drifted => "DRIFTED",
        pb::DriftState::Ambiguous => "ambiguous",
    }
}

pub(crate) fn action_name(a: pb::RecalibrationAction) -> &'static str {
    match a {
        pb::RecalibrationAction::Unspecified => "unspecified",
        pb::RecalibrationAction::None => "none",
        pb::RecalibrationAction::Goniometer => "goniometer",
        pb::RecalibrationAction::MocapLab => "mocap lab",
    }
}

pub(crate) fn request_state_name(s: pb::RecalibrationRequestState) -> &'static str {
    match s {
        pb::RecalibrationRequestState::Unspecified => "unspecified",
        pb::RecalibrationRequestState::Open => "open",
        pb::RecalibrationRequestState::Calibrating => "calibrating",
        pb::RecalibrationRequestState::Review => "review",
        pb::RecalibrationRequestState::Resolved => "resolved",
    }
}

pub(crate) fn verdict_name(v: pb::ReviewVerdict) -> &'static str {
    match v {
        pb::ReviewVerdict::Unspecified => "unspecified",
        pb::ReviewVerdict::Better => "better",
        pb::ReviewVerdict::Similar => "similar",
        pb::ReviewVerdict::Worse => "WORSE",
        pb::ReviewVerdict::NoActive => "no active version",
    }
}
