//! What arrives on the wire as frames, checked: an upload's header and
//! messages into a session, a Fuse frame into readings. Pure functions, so
//! the fuzz tests (`fuzz`) drive exactly what the RPCs run.

use nalgebra::Vector3;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::upload_session_request::Part as UploadPart;
use trunkcal_proto::wire;

use super::convert::{parse_recipient, session_kind, unix_ms};
use super::error::{ApiError, invalid};
use super::text_limits::{NOTES, SENSOR_NAME};
use crate::store::{SessionKind, UnixMs};
use trunkcal_engine::fusion::MAX_SENSORS;
use trunkcal_engine::session::{RawFrame, Session};

#[cfg(test)]
mod fuzz;

/// One uploaded frame → raw frame, naming the frame in errors.
pub(crate) fn raw_frame(index: usize, f: &pb::Frame, sensors: usize) -> Result<RawFrame, ApiError> {
    wire::raw_frame(index, f, sensors).map_err(|e| invalid(&e.field, e.message))
}

/// An upload's first message, checked (all but the recipient's sensors,
/// which need the recipient).
#[derive(Debug)]
pub(crate) struct UploadHeader {
    pub(crate) recipient_id: String,
    pub(crate) kind: SessionKind,
    pub(crate) recorded_at: UnixMs,
    pub(crate) header: pb::SessionHeader,
}

pub(crate) fn upload_header(
    first: Option<pb::UploadSessionRequest>,
) -> Result<UploadHeader, ApiError> {
    let header = match first {
        Some(pb::UploadSessionRequest {
            part: Some(UploadPart::Header(h)),
        }) => h,
        _ => {
            return Err(invalid(
                "header",
                "the first message must carry the session header",
            ));
        }
    };
    let recipient_id = parse_recipient("header.parent", &header.parent)?;
    let kind = session_kind("header.kind", header.kind)?;
    if !(header.sample_rate_hz.is_finite() && header.sample_rate_hz > 0.0) {
        return Err(invalid(
            "header.sample_rate_hz",
            "must be a positive number of hertz",
        ));
    }
    // Within the Timestamp range here; not in the future is checked
    // against the configured clock skew by the RPC.
    let recorded_at = match &header.recorded_at {
        Some(t) => unix_ms("header.recorded_at", t)?,
        None => UnixMs::now(),
    };
    NOTES.check("header.notes", &header.notes)?;
    SENSOR_NAME.check_each("header.sensors", &header.sensors, MAX_SENSORS)?;
    Ok(UploadHeader {
        recipient_id,
        kind,
        recorded_at,
        header,
    })
}

/// What the server may hold for one staged frame of `sensors` sensors,
/// counted against `--max-staged-bytes`: the [`RawFrame`] with its readings
/// (and an allocator's overhead for them) as the frame waits for the commit,
/// and as much again for its copy at the commit (the columns of the
/// [`Session`], then its encoded chunks), when both briefly exist. For 16
/// sensors: 2 × (72 + 16 + 16 × 24) = 944 bytes.
pub fn staged_frame_bytes(sensors: usize) -> u64 {
    const ALLOCATION_OVERHEAD: usize = 16;
    let raw = std::mem::size_of::<RawFrame>()
        + ALLOCATION_OVERHEAD
        + sensors * std::mem::size_of::<Vector3<f64>>();
    2 * raw as u64
}

/// The frames of an upload as its messages arrive after the header: each
/// frame checked on arrival ([`raw_frame`]), the whole session when the
/// commit arrives ([`UploadFrames::finish`]).
#[derive(Debug)]
pub(crate) struct UploadFrames {
    sensors: Vec<String>,
    max_frames: usize,
    frames: Vec<RawFrame>,
    announced: Option<i64>,
}

impl UploadFrames {
    /// For a session of `sensors`, holding at most `max_frames` frames.
    pub(crate) fn new(sensors: Vec<String>, max_frames: usize) -> Self {
        UploadFrames {
            sensors,
            max_frames,
            frames: Vec::new(),
            announced: None,
        }
    }

    /// Frames the message carries (for rate limits, before [`Self::push`]).
    pub(crate) fn frames_in(msg: &pb::UploadSessionRequest) -> usize {
        match &msg.part {
            Some(UploadPart::Chunk(c)) => c.frames.len(),
            _ => 0,
        }
    }

    /// One message after the header.
    pub(crate) fn push(&mut self, msg: pb::UploadSessionRequest) -> Result<(), ApiError> {
        if self.announced.is_some() {
            return Err(invalid("end", "must be the last message of the upload"));
        }
        match msg.part {
            Some(UploadPart::End(end)) => self.announced = Some(end.frame_count),
            Some(UploadPart::Chunk(chunk)) => {
                if chunk.frames.len() > self.max_frames - self.frames.len() {
                    return Err(ApiError::ResourceExhausted(format!(
                        "max_session_frames: a session holds at most {} frames",
                        self.max_frames
                    )));
                }
                let n = self.sensors.len();
                for f in &chunk.frames {
                    self.frames.push(raw_frame(self.frames.len(), f, n)?);
                }
            }
            Some(UploadPart::Header(_)) => return Err(invalid("header", "sent twice")),
            None => return Err(invalid("part", "empty message")),
        }
        Ok(())
    }

    /// The stream ended: the session, if it was committed with the right
    /// frame count and is valid as a whole.
    pub(crate) fn finish(self) -> Result<Session, ApiError> {
        match self.announced {
            None => {
                return Err(ApiError::Aborted(
                    "end: the upload stream ended without its end message; nothing was stored \
                     (send UploadEnd with the frame count to commit)"
                        .into(),
                ));
            }
            Some(n) if n != self.frames.len() as i64 => {
                return Err(invalid(
                    "end.frame_count",
                    format!(
                        "{n} frames announced, {} received; nothing was stored",
                        self.frames.len()
                    ),
                ));
            }
            Some(_) => {}
        }
        Ok(Session::new(self.sensors, self.frames)?)
    }
}

/// A Fuse frame's readings for `sensors` sensors, checked: three values a
/// sensor, each within ±16 g or NaN (a dropout), a finite time no earlier
/// than `last_t`. The error is the frame's `error` text.
pub(crate) fn fuse_readings(
    f: &pb::FuseFrame,
    sensors: usize,
    last_t: f64,
) -> Result<[Vector3<f64>; MAX_SENSORS], String> {
    if sensors > MAX_SENSORS {
        return Err(format!(
            "{sensors} sensors: at most {MAX_SENSORS} are supported"
        ));
    }
    if f.accel.len() != 3 * sensors {
        return Err(format!(
            "accel: expected {} values ({sensors} sensors × x, y, z), got {}",
            3 * sensors,
            f.accel.len()
        ));
    }
    if let Some(e) = wire::accel_out_of_range(&f.accel) {
        return Err(format!("{e}: {}", wire::ACCEL_RANGE_MESSAGE));
    }
    if !f.t.is_finite() {
        return Err(format!(
            "t: must be a finite number of seconds, got {}",
            f.t
        ));
    }
    if f.t < last_t {
        return Err(format!(
            "t: {} goes back in time (previous frame t = {last_t})",
            f.t
        ));
    }
    let mut readings = [Vector3::zeros(); MAX_SENSORS];
    for (k, c) in f.accel.chunks_exact(3).enumerate() {
        readings[k] = Vector3::new(c[0], c[1], c[2]);
    }
    Ok(readings)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_staged_frame_is_charged_for_both_of_its_forms() {
        // The README's limits table quotes these.
        assert_eq!(staged_frame_bytes(16), 944);
        assert_eq!(staged_frame_bytes(6), 464);
    }
}
