//! How the CLI shows server resources: plain-text tables for people, one JSON
//! value per command for `--json`.

pub(crate) mod admin;
pub(crate) mod drift;
pub(crate) mod own_prior;

use std::fmt::Write as _;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::{Value, json};
use trunkcal::pb;

use crate::labels::{fusion_name, job_state_name, method_name, session_kind_name, solver_name};
use crate::output::{fixed, scores_table, table};

/// RFC 3339 with milliseconds, UTC; empty for an absent time.
pub(crate) fn time(t: Option<&prost_types::Timestamp>) -> String {
    let Some(t) = t else {
        return String::new();
    };
    if t.seconds < 0 || !(0..1_000_000_000).contains(&t.nanos) {
        return format!("{}s", t.seconds);
    }
    let st: SystemTime = UNIX_EPOCH + Duration::new(t.seconds as u64, t.nanos as u32);
    humantime::format_rfc3339_millis(st).to_string()
}

/// `2027-02-15 09:13 UTC`: a recording's date and minute, for a figure's
/// subtitle.
pub(crate) fn date_time_utc(t: &prost_types::Timestamp) -> String {
    let full = time(Some(t));
    match (full.get(..10), full.get(11..16)) {
        (Some(day), Some(minute)) if full.len() > 16 => format!("{day} {minute} UTC"),
        _ => full,
    }
}

fn time_json(t: Option<&prost_types::Timestamp>) -> Value {
    match t {
        Some(_) => Value::String(time(t)),
        None => Value::Null,
    }
}

/// A finite number, or JSON null (NaN r of a constant series).
fn num(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

// ---------------------------------------------------------------------------
// Recipients

pub(crate) fn recipient_json(r: &pb::Recipient) -> Value {
    json!({
        "name": r.name,
        "external_code": r.external_code,
        "display_name": r.display_name,
        "sensors": r.sensors.iter().map(|s| json!({"name": s.name, "site": s.site})).collect::<Vec<_>>(),
        "notes": r.notes,
        "create_time": time_json(r.create_time.as_ref()),
        "update_time": time_json(r.update_time.as_ref()),
        "active_calibration_version": r.active_calibration_version,
    })
}

pub(crate) fn recipient_text(r: &pb::Recipient) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{}", r.name);
    let _ = writeln!(out, "  code:      {}", r.external_code);
    let _ = writeln!(out, "  name:      {}", r.display_name);
    let _ = writeln!(
        out,
        "  sensors:   {}",
        r.sensors
            .iter()
            .map(|s| if s.site.is_empty() {
                s.name.clone()
            } else {
                format!("{} ({})", s.name, s.site)
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        out,
        "  active calibration: {}",
        if r.active_calibration_version == 0 {
            "none".to_string()
        } else {
            format!("version {}", r.active_calibration_version)
        }
    );
    if !r.notes.is_empty() {
        let _ = writeln!(out, "  notes:     {}", r.notes);
    }
    let _ = writeln!(out, "  created:   {}", time(r.create_time.as_ref()));
    out
}

/// A recipient as a person reads it: the code, then the sensors with their
/// body sites (`SCI-003: s1 right-chest, s2 left-chest`).
pub(crate) fn recipient_label(r: &pb::Recipient) -> String {
    let code = if r.external_code.is_empty() {
        r.name.clone()
    } else {
        r.external_code.clone()
    };
    format!("{code}: {}", sites(r))
}

/// The sensors with their body sites: `s1 right-chest, s2 left-chest`.
pub(crate) fn sites(r: &pb::Recipient) -> String {
    let sensors: Vec<String> = r
        .sensors
        .iter()
        .map(|s| {
            if s.site.is_empty() {
                s.name.clone()
            } else {
                format!("{} {}", s.name, s.site)
            }
        })
        .collect();
    sensors.join(", ")
}

pub(crate) fn recipients_table(rs: &[pb::Recipient]) -> String {
    let rows: Vec<Vec<String>> = rs
        .iter()
        .map(|r| {
            vec![
                r.name.clone(),
                r.external_code.clone(),
                r.display_name.clone(),
                sites(r),
                if r.active_calibration_version == 0 {
                    "-".into()
                } else {
                    r.active_calibration_version.to_string()
                },
                time(r.create_time.as_ref()),
            ]
        })
        .collect();
    table(
        &[
            "name",
            "code",
            "display name",
            "sensors (body site)",
            "active",
            "created",
        ],
        &rows,
    )
}

// ---------------------------------------------------------------------------
// Sessions

pub(crate) fn session_json(s: &pb::Session) -> Value {
    let st = s.stats.unwrap_or_default();
    json!({
        "name": s.name,
        "kind": session_kind_name(s.kind()),
        "sample_rate_hz": num(s.sample_rate_hz),
        "sensors": s.sensors,
        "recorded_at": time_json(s.recorded_at.as_ref()),
        "notes": s.notes,
        "create_time": time_json(s.create_time.as_ref()),
        "stats": {
            "frames": st.frames,
            "trials": st.trials,
            "duration_s": num(st.duration_s),
            "reference_frames": st.reference_frames,
            "reference_coverage": num(st.reference_coverage),
        },
    })
}

pub(crate) fn session_text(s: &pb::Session) -> String {
    let st = s.stats.unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "{}", s.name);
    let _ = writeln!(out, "  kind:        {}", session_kind_name(s.kind()));
    let _ = writeln!(
        out,
        "  frames:      {} ({} trials, {:.1} s at {} Hz)",
        st.frames, st.trials, st.duration_s, s.sample_rate_hz
    );
    let _ = writeln!(
        out,
        "  references:  {} frames ({:.1}%)",
        st.reference_frames,
        100.0 * st.reference_coverage
    );
    let _ = writeln!(out, "  sensors:     {}", s.sensors.join(", "));
    let _ = writeln!(out, "  recorded at: {}", time(s.recorded_at.as_ref()));
    if !s.notes.is_empty() {
        let _ = writeln!(out, "  notes:       {}", s.notes);
    }
    out
}

pub(crate) fn sessions_table(ss: &[pb::Session]) -> String {
    let rows: Vec<Vec<String>> = ss
        .iter()
        .map(|s| {
            let st = s.stats.unwrap_or_default();
            vec![
                s.name.clone(),
                session_kind_name(s.kind()).into(),
                st.frames.to_string(),
                st.trials.to_string(),
                format!("{:.1}", st.duration_s),
                format!("{:.0}%", 100.0 * st.reference_coverage),
                time(s.recorded_at.as_ref()),
            ]
        })
        .collect();
    table(
        &[
            "name",
            "kind",
            "frames",
            "trials",
            "seconds",
            "references",
            "recorded at",
        ],
        &rows,
    )
}

// ---------------------------------------------------------------------------
// Metrics and calibrations

fn axis_json(m: Option<&pb::AxisMetrics>) -> Value {
    let m = m.cloned().unwrap_or_default();
    let one = |a: Option<pb::AxisMetric>| {
        let a = a.unwrap_or_default();
        json!({"rmse_deg": num(a.rmse_deg), "r": num(a.r)})
    };
    json!({"pitch": one(m.pitch), "roll": one(m.roll)})
}

/// The same shape as `local evaluate --json`.
pub(crate) fn metrics_json(m: &pb::Metrics) -> Value {
    let fusion: serde_json::Map<String, Value> = m
        .fusions
        .iter()
        .map(|f| {
            (
                fusion_name(f.fusion()).to_string(),
                axis_json(f.metrics.as_ref()),
            )
        })
        .collect();
    json!({
        "samples": m.samples,
        "default_fusion": fusion_name(m.default_fusion()),
        "fusion": fusion,
        "sensors": m.sensors.iter().map(|s| {
            let mut v = axis_json(s.metrics.as_ref());
            v["name"] = Value::String(s.sensor.clone());
            v
        }).collect::<Vec<_>>(),
        "no_estimate": m.no_estimate,
    })
}

fn axis_cells(m: Option<&pb::AxisMetrics>) -> Vec<String> {
    let m = m.cloned().unwrap_or_default();
    let p = m.pitch.unwrap_or_default();
    let r = m.roll.unwrap_or_default();
    vec![
        fixed(p.rmse_deg, 2),
        fixed(p.r, 3),
        fixed(r.rmse_deg, 2),
        fixed(r.r, 3),
    ]
}

/// The metrics as `local evaluate` prints them.
pub(crate) fn metrics_table(m: &pb::Metrics) -> String {
    let mut rows = Vec::new();
    for f in &m.fusions {
        let name = if f.fusion == m.default_fusion {
            format!("fusion {} (default)", fusion_name(f.fusion()))
        } else {
            format!("fusion {}", fusion_name(f.fusion()))
        };
        let mut row = vec![name];
        row.extend(axis_cells(f.metrics.as_ref()));
        rows.push(row);
    }
    for s in &m.sensors {
        let mut row = vec![format!("sensor {}", s.sensor)];
        row.extend(axis_cells(s.metrics.as_ref()));
        rows.push(row);
    }
    scores_table(m.samples, m.no_estimate, &rows)
}

fn spec_json(s: Option<&pb::CalibrationSpec>) -> Value {
    let s = s.cloned().unwrap_or_default();
    json!({
        "training_session": s.training_session,
        "training_trials": s.training_trials,
        "test_session": s.test_session,
        "test_trials": s.test_trials,
        "method": method_name(s.method()),
        "solver": solver_name(s.solver()),
        "starts": s.starts,
        "hold_seconds": num(s.hold_seconds),
        "lean_on": own_prior::lean_on_json(&s),
        "leaned_on_version": s.leaned_on_version,
    })
}

pub(crate) fn calibration_json(c: &pb::Calibration, with_document: bool) -> Value {
    let mut v = json!({
        "name": c.name,
        "version": c.version,
        "spec": spec_json(c.spec.as_ref()),
        "create_time": time_json(c.create_time.as_ref()),
        "job": c.job,
        "default_fusion": fusion_name(c.default_fusion()),
        "training_metrics": c.training_metrics.as_ref().map(metrics_json),
        "test_metrics": c.test_metrics.as_ref().map(metrics_json),
        "active": c.active,
        "activations": c.activations.iter().map(|a| json!({
            "activate_time": time_json(a.activate_time.as_ref()),
            "actor": a.actor,
            "reason": a.reason,
        })).collect::<Vec<_>>(),
        "warnings": c.warnings,
        "own_prior": own_prior::own_prior_json(c.own_prior.as_ref()),
    });
    if with_document {
        v["document"] = serde_json::from_str(&c.document_json)
            .unwrap_or(Value::String(c.document_json.clone()));
    }
    v
}

pub(crate) fn calibration_text(c: &pb::Calibration) -> String {
    let spec = c.spec.clone().unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "{}{}", c.name, if c.active { " (active)" } else { "" });
    let _ = writeln!(
        out,
        "  method {}, solver {}, default fusion {}",
        method_name(spec.method()),
        solver_name(spec.solver()),
        fusion_name(c.default_fusion())
    );
    let _ = writeln!(
        out,
        "  trained on {} trials {}",
        spec.training_session,
        if spec.training_trials.is_empty() {
            "(default)"
        } else {
            &spec.training_trials
        }
    );
    let _ = writeln!(
        out,
        "  created {} by {}",
        time(c.create_time.as_ref()),
        c.job
    );
    if let Some(u) = &c.own_prior {
        let _ = writeln!(out, "  {}", own_prior::own_prior_line(u));
    }
    for a in &c.activations {
        let why = if a.reason.is_empty() {
            String::new()
        } else {
            // A reason may span lines; the listing keeps one per activation.
            format!(": {}", a.reason.lines().collect::<Vec<_>>().join(" "))
        };
        let _ = writeln!(
            out,
            "  activated {} by {}{why}",
            time(a.activate_time.as_ref()),
            a.actor
        );
    }
    for w in &c.warnings {
        let _ = writeln!(out, "  warning: {w}");
    }
    if let Some(m) = &c.training_metrics {
        out += "\ntraining fit:\n";
        out += &metrics_table(m);
    }
    if let Some(m) = &c.test_metrics {
        let _ = writeln!(
            out,
            "\ntest on {} trials {}:",
            spec.test_session,
            if spec.test_trials.is_empty() {
                "(second half)"
            } else {
                &spec.test_trials
            }
        );
        out += &metrics_table(m);
    }
    out
}

/// Test (else training) RMSE of the default fusion, pitch and roll.
pub(crate) fn default_rmse(m: &pb::Metrics) -> Option<(f64, f64)> {
    let f = m.fusions.iter().find(|f| f.fusion == m.default_fusion)?;
    let a = f.metrics.as_ref()?;
    Some((a.pitch.as_ref()?.rmse_deg, a.roll.as_ref()?.rmse_deg))
}

/// One row per version. Training and test errors are separate columns: a
/// training error flatters its own version, so the two are never mixed in
/// one column (issue 12); "-" where a version has no test session.
pub(crate) fn calibrations_table(cs: &[pb::Calibration]) -> String {
    let pair = |m: Option<&pb::Metrics>| {
        let (p, r) = m.and_then(default_rmse).unwrap_or((f64::NAN, f64::NAN));
        [fixed(p, 2), fixed(r, 2)]
    };
    let rows: Vec<Vec<String>> = cs
        .iter()
        .map(|c| {
            let spec = c.spec.clone().unwrap_or_default();
            let [train_p, train_r] = pair(c.training_metrics.as_ref());
            let [test_p, test_r] = pair(c.test_metrics.as_ref());
            vec![
                c.version.to_string(),
                if c.active { "*".into() } else { String::new() },
                method_name(spec.method()).into(),
                solver_name(spec.solver()).into(),
                fusion_name(c.default_fusion()).into(),
                train_p,
                train_r,
                test_p,
                test_r,
                time(c.create_time.as_ref()),
            ]
        })
        .collect();
    let mut out = table(
        &[
            "version",
            "active",
            "method",
            "solver",
            "fusion",
            "train pitch RMSE°",
            "train roll RMSE°",
            "test pitch RMSE°",
            "test roll RMSE°",
            "created",
        ],
        &rows,
    );
    out.push_str(
        "train: on the version's own training rows (optimistic); test: on its held-out test session\n",
    );
    out
}

// ---------------------------------------------------------------------------
// Jobs

/// What became of a cancel request, where the state alone does not say:
/// `None` for a job nobody cancelled and for a cancelled one.
fn cancel_note(j: &pb::Job) -> Option<&'static str> {
    if !j.cancel_requested {
        return None;
    }
    match j.state() {
        pb::JobState::Cancelled => None,
        pb::JobState::Succeeded => Some("cancel came too late: the version was stored first"),
        pb::JobState::Failed => Some("cancel requested, but the job failed first"),
        _ => Some("cancelling"),
    }
}

/// The state, with a pending (or too late) cancellation after it.
pub(crate) fn job_state_text(j: &pb::Job) -> String {
    let state = job_state_name(j.state());
    match cancel_note(j) {
        Some(note) => format!("{state}, {note}"),
        None => state.to_string(),
    }
}

pub(crate) fn job_json(j: &pb::Job) -> Value {
    json!({
        "name": j.name,
        "recipient": j.recipient,
        "state": job_state_name(j.state()),
        "done": j.done,
        "progress": num(j.progress),
        "stage": j.stage,
        "create_time": time_json(j.create_time.as_ref()),
        "start_time": time_json(j.start_time.as_ref()),
        "end_time": time_json(j.end_time.as_ref()),
        "error": j.error,
        "calibration": j.calibration,
        "attempts": j.attempts,
        "wait_reason": j.wait_reason,
        "cancel_requested": j.cancel_requested,
    })
}

pub(crate) fn job_text(j: &pb::Job) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{}", j.name);
    let _ = writeln!(out, "  recipient: {}", j.recipient);
    let _ = writeln!(
        out,
        "  state:     {} ({:.0}%{})",
        job_state_text(j),
        100.0 * j.progress,
        if j.stage.is_empty() {
            String::new()
        } else {
            format!(", {}", j.stage)
        }
    );
    let _ = writeln!(out, "  created:   {}", time(j.create_time.as_ref()));
    if j.start_time.is_some() {
        let _ = writeln!(out, "  started:   {}", time(j.start_time.as_ref()));
    }
    if j.end_time.is_some() {
        let _ = writeln!(out, "  ended:     {}", time(j.end_time.as_ref()));
    }
    if !j.calibration.is_empty() {
        let _ = writeln!(out, "  calibration: {}", j.calibration);
    }
    if !j.error.is_empty() {
        let _ = writeln!(out, "  error:     {}", j.error);
    }
    if !j.wait_reason.is_empty() {
        let _ = writeln!(out, "  waiting:   {}", j.wait_reason);
    }
    out
}

/// `codes`: recipient name → the clinic's code, shown instead of the name
/// where known.
pub(crate) fn jobs_table(
    js: &[pb::Job],
    codes: &std::collections::HashMap<String, String>,
) -> String {
    let rows: Vec<Vec<String>> = js
        .iter()
        .map(|j| {
            vec![
                j.name.clone(),
                codes
                    .get(&j.recipient)
                    .filter(|c| !c.is_empty())
                    .unwrap_or(&j.recipient)
                    .clone(),
                job_state_text(j),
                format!("{:.0}%", 100.0 * j.progress),
                j.stage.clone(),
                if !j.error.is_empty() {
                    j.error.clone()
                } else if !j.wait_reason.is_empty() {
                    format!("waiting: {}", j.wait_reason)
                } else {
                    j.calibration.clone()
                },
                time(j.create_time.as_ref()),
            ]
        })
        .collect();
    table(
        &[
            "name",
            "recipient",
            "state",
            "progress",
            "stage",
            "result",
            "created",
        ],
        &rows,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_rfc3339() {
        let t = prost_types::Timestamp {
            seconds: 86_400,
            nanos: 5_000_000,
        };
        assert_eq!(time(Some(&t)), "1970-01-02T00:00:00.005Z");
        assert_eq!(time(None), "");
    }

    #[test]
    fn subtitles_give_the_date_and_minute() {
        let t = prost_types::Timestamp {
            seconds: 1_802_682_780,
            nanos: 500_000_000,
        };
        assert_eq!(date_time_utc(&t), "2027-02-15 09:13 UTC");
    }

    #[test]
    fn nan_is_null() {
        let m = pb::Metrics {
            samples: 3,
            default_fusion: pb::Fusion::Gain as i32,
            fusions: vec![pb::FusionMetrics {
                fusion: pb::Fusion::Gain as i32,
                metrics: Some(pb::AxisMetrics {
                    pitch: Some(pb::AxisMetric {
                        rmse_deg: 1.5,
                        r: f64::NAN,
                    }),
                    roll: None,
                }),
            }],
            ..Default::default()
        };
        let v = metrics_json(&m);
        assert_eq!(v["fusion"]["gain"]["pitch"]["rmse_deg"], 1.5);
        assert!(v["fusion"]["gain"]["pitch"]["r"].is_null());
        assert_eq!(v["default_fusion"], "gain");
        assert!(metrics_table(&m).contains("fusion gain (default)"));
    }

    #[test]
    fn a_waiting_job_says_why_in_every_form() {
        let reason = "the version is fitted but cannot be stored yet, because the server's \
                      storage is full (its disk, or --max-db-bytes): RESOURCE_EXHAUSTED";
        let j = pb::Job {
            name: "jobs/j1".into(),
            recipient: "recipients/r1".into(),
            state: pb::JobState::Running as i32,
            progress: 1.0,
            stage: "fusion".into(),
            wait_reason: reason.into(),
            ..Default::default()
        };
        assert!(
            jobs_table(std::slice::from_ref(&j), &Default::default())
                .contains(&format!("waiting: {reason}"))
        );
        assert!(job_text(&j).contains(&format!("  waiting:   {reason}\n")));
        assert_eq!(job_json(&j)["wait_reason"], reason);
    }

    #[test]
    fn a_cancel_request_shows_in_every_form_until_and_after_the_end() {
        let job = |state: pb::JobState, cancel_requested| pb::Job {
            name: "jobs/j1".into(),
            state: state as i32,
            cancel_requested,
            ..Default::default()
        };
        let forms = |j: &pb::Job| {
            let table = jobs_table(std::slice::from_ref(j), &Default::default());
            (table, job_text(j), job_json(j))
        };
        let (table, text, json) = forms(&job(pb::JobState::Running, true));
        assert!(table.contains("running, cancelling"), "{table}");
        assert!(
            text.contains("  state:     running, cancelling (0%)\n"),
            "{text}"
        );
        assert_eq!(json["cancel_requested"], true);
        let (table, text, _) = forms(&job(pb::JobState::Succeeded, true));
        assert!(table.contains("succeeded, cancel came too late"), "{table}");
        assert!(text.contains("succeeded, cancel came too late"), "{text}");
        let (_, text, _) = forms(&job(pb::JobState::Failed, true));
        assert!(text.contains("failed, cancel requested, but the job failed first"));
        for j in [
            job(pb::JobState::Cancelled, true),
            job(pb::JobState::Running, false),
        ] {
            let (table, text, json) = forms(&j);
            assert!(!table.contains(", cancel"), "{table}");
            let state = job_state_name(j.state());
            assert!(
                text.contains(&format!("  state:     {state} (0%)\n")),
                "{text}"
            );
            assert_eq!(json["cancel_requested"], j.cancel_requested);
        }
    }
}
