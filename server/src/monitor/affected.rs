//! What a clinic must be told when a module is confirmed moved: since when
//! the calibration's output was affected, and which recorded sessions and
//! Fuse wear fall after that (measured with the old calibration).

use super::{MonitorError, RecordingSource, Report};
use crate::store::{SessionKind, Store, UnixMs, WearSource};
use trunkcal_engine::drift::DriftStatus;

/// At most this many affected recordings are listed (all are counted).
pub(crate) const MAX_LISTED: usize = 100;
/// Sessions are counted at most this far (pages of 100).
const MAX_COUNTED_PAGES: usize = 50;

/// One recording after the onset.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct AffectedRecording {
    /// The stored session, if it was stored (an upload or a recorded stream).
    pub(crate) session_id: Option<String>,
    pub(crate) kind: SessionKind,
    pub(crate) streamed: bool,
    pub(crate) at: UnixMs,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Affected {
    pub(crate) since: UnixMs,
    /// Oldest first, at most [`MAX_LISTED`].
    pub(crate) recordings: Vec<AffectedRecording>,
    pub(crate) total: usize,
}

/// The earliest time from which a flagged sensor may have been wrong: its
/// last agreeing recording before the onset (or the onset when none came
/// before), the earliest over the flagged sensors.
pub(crate) fn affected_since(report: &Report) -> Option<UnixMs> {
    report
        .verdict
        .sensors
        .iter()
        .filter(|s| matches!(s.status, DriftStatus::Drifted | DriftStatus::Ambiguous))
        .filter_map(|s| s.last_agreed_s.or(s.since_s))
        .fold(None, |m: Option<f64>, t| Some(m.map_or(t, |m| m.min(t))))
        .map(|t| UnixMs((t * 1000.0).round() as i64))
}

/// Every session recorded after `since` (any kind) and every Fuse stream
/// after it that was not recorded, oldest first.
pub(crate) async fn affected_recordings(
    store: &Store,
    recipient_id: &str,
    since: UnixMs,
    sources: &[RecordingSource],
) -> Result<Affected, MonitorError> {
    // Strictly after: the recording at `since` itself still agreed.
    let after = UnixMs(since.0.saturating_add(1));
    let streamed_sessions: Vec<&str> = sources
        .iter()
        .filter(|s| s.source == WearSource::Fuse)
        .filter_map(|s| s.session_id.as_deref())
        .collect();
    let mut all: Vec<AffectedRecording> = Vec::new();
    let mut token: Option<String> = None;
    for _ in 0..MAX_COUNTED_PAGES {
        let page = store
            .list_sessions(recipient_id, None, Some(after), None, 100, token.as_deref())
            .await?;
        all.extend(page.items.into_iter().map(|s| AffectedRecording {
            streamed: streamed_sessions.contains(&s.id.as_str()),
            session_id: Some(s.id),
            kind: s.kind,
            at: s.recorded_at,
        }));
        token = page.next_page_token;
        if token.is_none() {
            break;
        }
    }
    all.extend(
        sources
            .iter()
            .filter(|s| s.source == WearSource::Fuse && s.session_id.is_none())
            .filter(|s| s.started_at.0 >= after.0)
            .map(|s| AffectedRecording {
                session_id: None,
                kind: SessionKind::Wear,
                streamed: true,
                at: s.started_at,
            }),
    );
    all.sort_by_key(|r| r.at.0);
    let total = all.len();
    all.truncate(MAX_LISTED);
    Ok(Affected {
        since,
        recordings: all,
        total,
    })
}
