//! What the wire carries, written once for the server, the client library
//! and the tests: session frames ⇄ [`pb::Frame`](crate::v1::Frame) and the
//! typed resource names of the API (`recipients/{id}`, …).

mod frames;
mod names;

pub use frames::{
    ACCEL_RANGE_MESSAGE, FrameError, MAX_ABS_ACCEL_G, accel_out_of_range, flat_readings, frame_pb,
    frames_pb, label_pb, raw_frame,
};
pub use names::{
    CalibrationName, ClinicName, JobName, NameError, RecalibrationRequestName, RecipientName,
    SessionName, TokenName,
};
