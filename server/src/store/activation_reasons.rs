//! Why a version was activated (issue 13): the reason given with an
//! activation, stored in `calibration_activations.reason` (SQLite migration 0009,
//! PostgreSQL 0002)
//! and as the detail of its `activate_calibration` audit event, in the
//! activation's own transaction.
//!
//! Kept apart from `calibrations.rs` while the store is being reshaped for
//! a second backend (this replaces `activate_calibration_keyed` and
//! `list_recipient_activations` there): [`activate_in`] is unchanged and the
//! reason is written onto the rows it has just inserted, which no other
//! writer can touch before the commit (the write transaction holds the
//! write lock on both backends). Re-activating the active version logs another activation.

use super::calibrations::{ActivationRecord, CalibrationRecord, activate_in, fetch_calibration};
use super::db::{self, Conn};
use super::requests::{self, RequestKey};
use super::{Store, StoreError, UnixMs};

/// One activation of one of a recipient's versions (with its reason).
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct ReasonedActivation {
    pub(crate) version: i64,
    pub(crate) activation: ActivationRecord,
}

/// Sets `reason` on the newest activation of the version and on the newest
/// audit event for it: the rows [`activate_in`] wrote in this transaction.
async fn record_reason(
    conn: &mut Conn,
    recipient_id: &str,
    version: i64,
    reason: &str,
) -> Result<(), StoreError> {
    db::query(
        "UPDATE calibration_activations SET reason = ? WHERE seq = \
         (SELECT MAX(seq) FROM calibration_activations WHERE recipient_id = ? AND version = ?)",
    )
    .bind(reason)
    .bind(recipient_id)
    .bind(version)
    .execute(&mut *conn)
    .await?;
    db::query(
        "UPDATE audit_events SET detail = ? WHERE seq = \
         (SELECT MAX(seq) FROM audit_events WHERE action = 'activate_calibration' AND target = ?)",
    )
    .bind(reason)
    .bind(format!("recipients/{recipient_id}/calibrations/{version}"))
    .execute(&mut *conn)
    .await?;
    Ok(())
}

impl Store {
    /// Makes `version` the served calibration, logging who did it and why,
    /// in one transaction with the request id `key`.
    pub(crate) async fn activate_calibration_with_reason(
        &self,
        recipient_id: &str,
        version: i64,
        actor: &str,
        reason: &str,
        key: Option<&RequestKey>,
    ) -> Result<CalibrationRecord, StoreError> {
        let mut tx = self.begin_write().await?;
        let mut c = activate_in(&mut tx, recipient_id, version, actor).await?;
        if !reason.is_empty() {
            record_reason(&mut tx, recipient_id, version, reason).await?;
            // `activate_in` read the record back before the reason was
            // written: read it again, so the answer shows the reason.
            c = fetch_calibration(&mut tx, recipient_id, version)
                .await?
                .ok_or_else(|| {
                    StoreError::not_found(
                        "calibration",
                        format!("{recipient_id} version {version}"),
                    )
                })?;
        }
        let name = format!("recipients/{recipient_id}/calibrations/{version}");
        requests::record(&mut tx, key, &name).await?;
        super::touch(&mut tx, recipient_id).await?;
        tx.commit().await?;
        Ok(c)
    }

    /// Every activation of any version of the recipient, oldest first, with
    /// its reason: the timeline of `ListCalibrationHistory`.
    pub(crate) async fn list_recipient_activations_with_reasons(
        &self,
        recipient_id: &str,
    ) -> Result<Vec<ReasonedActivation>, StoreError> {
        let rows = db::query(
            "SELECT version, activated_at, actor, reason FROM calibration_activations \
             WHERE recipient_id = ? ORDER BY seq",
        )
        .bind(recipient_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(ReasonedActivation {
                    version: r.try_get("version")?,
                    activation: ActivationRecord {
                        activated_at: UnixMs(r.try_get("activated_at")?),
                        actor: r.try_get("actor")?,
                        reason: r.try_get("reason")?,
                    },
                })
            })
            .collect::<Result<_, sqlx::Error>>()
            .map_err(StoreError::from)
    }
}

#[cfg(test)]
mod tests {
    use crate::store::tests::{make_version, on_both_backends, open, open_postgres, recipient};

    on_both_backends! {
        // The reason lands on this activation only, and in its audit event.
        #[tokio::test]
        async fn the_reason_is_kept_with_its_activation_and_audited() {
            let (_dir, store) = open().await;
            let r = recipient(&store, "A").await.id;
            let v1 = make_version(&store, &r).await.version;
            let v2 = make_version(&store, &r).await.version;
            store
                .activate_calibration_with_reason(&r, v1, "Dr A", "", None)
                .await
                .unwrap();
            let answer = store
                .activate_calibration_with_reason(&r, v2, "Dr B", "v1 drifted on L1", None)
                .await
                .unwrap();
            // The answer shows the activation it made, with its reason.
            let last = answer.activations.last().unwrap();
            assert_eq!((last.actor.as_str(), last.reason.as_str()), ("Dr B", "v1 drifted on L1"));
            store
                .activate_calibration_with_reason(&r, v1, "Dr A", "roll back: v2 worse", None)
                .await
                .unwrap();
            let t = store
                .list_recipient_activations_with_reasons(&r)
                .await
                .unwrap();
            let got: Vec<_> = t
                .iter()
                .map(|a| (a.version, a.activation.actor.as_str(), a.activation.reason.as_str()))
                .collect();
            assert_eq!(
                got,
                [
                    (v1, "Dr A", ""),
                    (v2, "Dr B", "v1 drifted on L1"),
                    (v1, "Dr A", "roll back: v2 worse"),
                ]
            );
            let audit = store.list_audit_events(100, None).await.unwrap();
            let details: Vec<_> = audit
                .items
                .iter()
                .filter(|e| e.action == "activate_calibration")
                .map(|e| (e.target.clone(), e.detail.clone()))
                .collect();
            let name = |v: i64| format!("recipients/{r}/calibrations/{v}");
            for want in [
                (name(v1), String::new()),
                (name(v2), "v1 drifted on L1".to_string()),
                (name(v1), "roll back: v2 worse".to_string()),
            ] {
                assert!(details.contains(&want), "{want:?} not in {details:?}");
            }
        }
    }
}
