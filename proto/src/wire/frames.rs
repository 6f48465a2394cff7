//! Session frames as [`pb::Frame`]: `accel` is x, y, z per sensor in g, in
//! the session's sensor order (Session CSV v1, `docs/session-csv.md`).

use nalgebra::Vector3;
use trunkcal_engine::session::{Posture, RawFrame, Session};

use crate::v1 as pb;

/// No body-worn accelerometer reports more than this (in g); a larger or
/// infinite value is corrupt input, not a measurement. NaN stays allowed: it
/// is the session format's dropout.
pub const MAX_ABS_ACCEL_G: f64 = 16.0;

/// Why an accel value was refused, as every error about it says.
pub const ACCEL_RANGE_MESSAGE: &str =
    "outside ±16 g (the largest acceleration a body-worn sensor reports); NaN marks a dropout";

/// A wire frame that is not a frame of the session it claims to be in.
/// `field` names the part (`frames[7].accel`), `message` says what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FrameError {
    pub field: String,
    pub message: String,
}

/// A posture label as the wire and the CSV write it (`""` while moving).
pub fn label_pb(l: Option<Posture>) -> String {
    l.map(|p| p.as_str().to_string()).unwrap_or_default()
}

/// Readings as `x, y, z` per sensor.
pub fn flat_readings(r: &[Vector3<f64>]) -> Vec<f64> {
    r.iter().flat_map(|v| [v.x, v.y, v.z]).collect()
}

/// Frame `i` of a session as the wire sends it.
pub fn frame_pb(s: &Session, i: usize) -> pb::Frame {
    pb::Frame {
        t: s.t(i),
        trial: s.trial(i),
        label: label_pb(s.label(i)),
        ref_pitch: s.ref_pitch(i),
        ref_roll: s.ref_roll(i),
        accel: flat_readings(s.frame_readings(i)),
    }
}

/// Every frame of a session as the wire sends it.
pub fn frames_pb(s: &Session) -> Vec<pb::Frame> {
    (0..s.len()).map(|i| frame_pb(s, i)).collect()
}

/// The first accel component that is infinite or beyond ±[`MAX_ABS_ACCEL_G`],
/// as `accel[j]`.
pub fn accel_out_of_range(accel: &[f64]) -> Option<String> {
    accel
        .iter()
        .position(|v| !v.is_nan() && v.abs() > MAX_ABS_ACCEL_G)
        .map(|j| format!("accel[{j}]"))
}

/// Wire frame number `index` of a session with `sensors` sensors → a raw
/// frame, naming the frame and field in the error.
pub fn raw_frame(index: usize, f: &pb::Frame, sensors: usize) -> Result<RawFrame, FrameError> {
    let field = |part: &str| format!("frames[{index}].{part}");
    if f.accel.len() != 3 * sensors {
        return Err(FrameError {
            field: field("accel"),
            message: format!(
                "expected {} values ({sensors} sensors × x, y, z), got {}",
                3 * sensors,
                f.accel.len()
            ),
        });
    }
    if let Some(e) = accel_out_of_range(&f.accel) {
        return Err(FrameError {
            field: field(&e),
            message: ACCEL_RANGE_MESSAGE.to_string(),
        });
    }
    let label = Posture::parse_label(&f.label).map_err(|e| FrameError {
        field: field("label"),
        message: e.to_string(),
    })?;
    Ok(RawFrame {
        t: f.t,
        trial: f.trial,
        label,
        ref_pitch: f.ref_pitch,
        ref_roll: f.ref_roll,
        readings: f
            .accel
            .chunks_exact(3)
            .map(|c| Vector3::new(c[0], c[1], c[2]))
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session() -> Session {
        let frame = |t: f64, label| RawFrame {
            t,
            trial: 1,
            label,
            ref_pitch: Some(2.5),
            ref_roll: None,
            readings: vec![
                Vector3::new(0.1, -0.2, 0.97),
                Vector3::new(f64::NAN, f64::NAN, f64::NAN),
            ],
        };
        Session::new(
            vec!["a".into(), "b".into()],
            vec![frame(0.0, Some(Posture::Upright)), frame(0.01, None)],
        )
        .unwrap()
    }

    #[test]
    fn a_frame_round_trips_bit_for_bit() {
        let s = session();
        for (i, f) in frames_pb(&s).iter().enumerate() {
            let back = raw_frame(i, f, 2).unwrap();
            let orig = s.raw_frame(i);
            assert_eq!(back.t.to_bits(), orig.t.to_bits());
            assert_eq!((back.trial, back.label), (orig.trial, orig.label));
            assert_eq!(
                (back.ref_pitch, back.ref_roll),
                (orig.ref_pitch, orig.ref_roll)
            );
            let bits = |r: &[Vector3<f64>]| {
                r.iter()
                    .flat_map(|v| [v.x.to_bits(), v.y.to_bits(), v.z.to_bits()])
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&back.readings), bits(&orig.readings));
        }
        assert_eq!(frames_pb(&s)[0].label, "upright");
        assert_eq!(frames_pb(&s)[1].label, "");
    }

    #[test]
    fn a_bad_frame_names_its_field() {
        let mut f = frame_pb(&session(), 0);
        let e = raw_frame(7, &f, 3).unwrap_err();
        assert_eq!(e.field, "frames[7].accel");
        assert_eq!(e.message, "expected 9 values (3 sensors × x, y, z), got 6");
        f.accel[4] = f64::INFINITY;
        assert_eq!(raw_frame(7, &f, 2).unwrap_err().field, "frames[7].accel[4]");
        f.accel[4] = 0.0;
        f.label = "sitting".into();
        assert_eq!(raw_frame(7, &f, 2).unwrap_err().field, "frames[7].label");
    }
}
