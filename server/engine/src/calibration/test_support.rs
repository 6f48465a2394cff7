//! Shared checks of the calibration tests.

use super::Calibration;
use crate::fusion::{FusedFrame, StreamState};
use crate::session::Session;

/// A fuser compiled from `cal`'s JSON document, fusing `s` in batches of
/// `batch` frames with its stream state carried from batch to batch, gives
/// the offline fuser's frames bit for bit (and the document round-trips).
/// Returns the offline frames.
pub(super) fn assert_streamed_equals_offline(
    cal: &Calibration,
    s: &Session,
    batch: usize,
) -> Vec<FusedFrame> {
    let back: Calibration = serde_json::from_str(&serde_json::to_string(cal).unwrap()).unwrap();
    assert_eq!(&back, cal);
    let (offline, streamed) = (cal.fuser().unwrap(), back.fuser().unwrap());
    let (mut a, mut b) = (StreamState::default(), StreamState::default());
    let mut frames = Vec::with_capacity(s.len());
    for chunk in (0..s.len()).collect::<Vec<_>>().chunks(batch) {
        let mut carried = b.clone();
        for &i in chunk {
            let x = offline.fuse(s.t(i), s.frame_readings(i), &mut a);
            let y = streamed.fuse(s.t(i), s.frame_readings(i), &mut carried);
            assert_eq!(x, y, "frame {i}");
            frames.push(x);
        }
        b = carried;
    }
    frames
}
