//! Recordings for the drift tests.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use super::still::{StillConfig, StillWindow, still_windows};
use crate::calibration::{Calibration, CalibrationOptions, calibrate};
use crate::rotation::SensorToTrunk;
use crate::simulate::{SimConfig, Stream, goniometer_protocol, simulate, stream_rng};

pub(super) fn rot(axis: Vector3<f64>, deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians()).matrix()
}

/// Ideal recipient, calibrated on its mocap session; a goniometer-protocol
/// recording with sensor `moved` rotated by `delta` (trunk frame).
pub(super) fn ideal_with_moved(
    moved: usize,
    delta: Matrix3<f64>,
) -> (Calibration, Vec<StillWindow>) {
    let cfg = SimConfig::ideal(9);
    let sim = simulate(&cfg).unwrap();
    let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
    let mut body = sim.body.clone();
    let s = &mut body.sensors[moved];
    s.trunk_from_sensor = SensorToTrunk::from_matrix(&(delta * s.trunk_from_sensor.matrix()));
    let path = goniometer_protocol(&cfg, &mut stream_rng(9, Stream::GoniometerProtocol));
    let session = body
        .record(&path, &mut stream_rng(9, Stream::GoniometerRecording))
        .unwrap();
    (
        cal,
        still_windows(&session, &StillConfig::default()).unwrap(),
    )
}

/// [`ideal_with_moved`] with nothing moved, made once per test binary (a
/// property test moves sensors by rotating the windows' directions).
pub(super) fn ideal() -> &'static (Calibration, Vec<StillWindow>) {
    static IDEAL: std::sync::OnceLock<(Calibration, Vec<StillWindow>)> = std::sync::OnceLock::new();
    IDEAL.get_or_init(|| ideal_with_moved(0, Matrix3::identity()))
}
