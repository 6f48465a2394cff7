//! Clinics, tokens and audit events as tables and JSON.

use serde_json::{Value, json};
use trunkcal::pb;

use super::{time, time_json};
use crate::output::table;

pub(crate) fn clinic_json(c: &pb::Clinic) -> Value {
    json!({
        "name": c.name,
        "display_name": c.display_name,
        "create_time": time_json(c.create_time.as_ref()),
    })
}

pub(crate) fn clinics_table(cs: &[pb::Clinic]) -> String {
    let rows: Vec<Vec<String>> = cs
        .iter()
        .map(|c| {
            vec![
                c.name.clone(),
                c.display_name.clone(),
                time(c.create_time.as_ref()),
            ]
        })
        .collect();
    table(&["name", "display name", "created"], &rows)
}

pub(crate) fn role_name(r: pb::Role) -> &'static str {
    match r {
        pb::Role::Admin => "admin",
        pb::Role::Clinician => "clinician",
        pb::Role::Device => "device",
        pb::Role::Unspecified => "unspecified",
    }
}

/// What a token may reach: its clinic or recipient, or "everything".
fn scope(t: &pb::Token) -> String {
    match t.role() {
        pb::Role::Clinician => t.clinic.clone(),
        pb::Role::Device => t.recipient.clone(),
        _ => "everything".into(),
    }
}

/// `revoked`, `expired` or `valid` at `now_s` (seconds since the epoch).
fn status(t: &pb::Token, now_s: i64) -> &'static str {
    if t.revoke_time.is_some() {
        "revoked"
    } else if t.expire_time.as_ref().is_some_and(|e| e.seconds <= now_s) {
        "expired"
    } else {
        "valid"
    }
}

fn now_s() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64)
}

pub(crate) fn token_json(t: &pb::Token) -> Value {
    json!({
        "name": t.name,
        "role": role_name(t.role()),
        "clinic": t.clinic,
        "recipient": t.recipient,
        "label": t.label,
        "status": status(t, now_s()),
        "create_time": time_json(t.create_time.as_ref()),
        "created_by": t.created_by,
        "expire_time": time_json(t.expire_time.as_ref()),
        "revoke_time": time_json(t.revoke_time.as_ref()),
    })
}

pub(crate) fn tokens_table(ts: &[pb::Token]) -> String {
    let now = now_s();
    let rows: Vec<Vec<String>> = ts
        .iter()
        .map(|t| {
            vec![
                t.name.clone(),
                role_name(t.role()).into(),
                scope(t),
                t.label.clone(),
                status(t, now).into(),
                time(t.create_time.as_ref()),
                time(t.expire_time.as_ref()),
            ]
        })
        .collect();
    table(
        &[
            "name", "role", "scope", "label", "status", "created", "expires",
        ],
        &rows,
    )
}

pub(crate) fn audit_json(e: &pb::AuditEvent) -> Value {
    json!({
        "time": time_json(e.time.as_ref()),
        "actor": e.actor,
        "action": e.action,
        "target": e.target,
        "detail": e.detail,
    })
}

pub(crate) fn audit_table(es: &[pb::AuditEvent]) -> String {
    let rows: Vec<Vec<String>> = es
        .iter()
        .map(|e| {
            vec![
                time(e.time.as_ref()),
                e.actor.clone(),
                e.action.clone(),
                e.target.clone(),
                e.detail.clone(),
            ]
        })
        .collect();
    table(&["time", "actor", "action", "target", "detail"], &rows)
}
