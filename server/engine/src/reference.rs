//! Reference trunk angles from optical markers (`docs/session-csv.md`, "Reference
//! angles from markers"): the trunk line SACR → C7, measured against lab up in
//! the body's sagittal and frontal planes.
//!
//! The body's heading comes from the pelvis (LASI − RASI points left), taken
//! while the subject stands upright so that bending and twisting during the
//! other postures do not tilt the planes the angles are measured in.

use nalgebra::Vector3;

use super::session::{MarkerFrame, Posture};
use super::units::TrunkAngles;

/// Below this length (mm, i.e. one micrometre) the averaged horizontal
/// LASI − RASI gives no usable direction. A real pelvis is ~200 mm wide, so
/// only coincident or vertically stacked markers (a labelling error) land here.
const MIN_HEADING_MM: f64 = 1e-3;

/// Why reference angles cannot be computed from a set of marker frames.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    #[error("{markers} marker frames but {labels} labels: they must be the same length")]
    LengthMismatch { markers: usize, labels: usize },
    #[error(
        "the pelvis gives no heading: the horizontal part of LASI − RASI, averaged over {frames} frames, is {length_mm:.3e} mm long"
    )]
    DegenerateHeading { frames: usize, length_mm: f64 },
    #[error("frame {frame}: marker {marker} is not a finite position")]
    NonFiniteMarker { frame: usize, marker: &'static str },
}

/// Reference pitch and roll (degrees) of every frame, from its C7 and SACR
/// markers, with the contract's signs (flexion +, left bending +).
///
/// `labels[i]` is frame `i`'s posture; the heading is averaged over the
/// `upright` frames that have both LASI and RASI (over all frames having both
/// when none of them is upright). Without any such frame the lab axes are the
/// body axes: X anterior, Y left.
pub fn reference_from_markers(
    markers: &[MarkerFrame],
    labels: &[Option<Posture>],
) -> Result<Vec<TrunkAngles>, ReferenceError> {
    if markers.len() != labels.len() {
        return Err(ReferenceError::LengthMismatch {
            markers: markers.len(),
            labels: labels.len(),
        });
    }
    check_finite(markers)?;

    let up = Vector3::z();
    let (forward, left) = match heading(markers, labels)? {
        Some(left) => (left.cross(&up), left),
        None => (Vector3::x(), Vector3::y()),
    };

    Ok(markers
        .iter()
        .map(|m| {
            let v = m.c7 - m.sacr;
            let vz = v.dot(&up);
            TrunkAngles::new(
                v.dot(&forward).atan2(vz).to_degrees(),
                v.dot(&left).atan2(vz).to_degrees(),
            )
        })
        .collect())
}

/// Rejects NaN or infinite coordinates up front, so that a marker gap is
/// reported where it is instead of turning into NaN angles or a NaN heading.
fn check_finite(markers: &[MarkerFrame]) -> Result<(), ReferenceError> {
    let finite = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
    for (frame, m) in markers.iter().enumerate() {
        let named = [
            ("C7", Some(&m.c7)),
            ("SACR", Some(&m.sacr)),
            ("LASI", m.lasi.as_ref()),
            ("RASI", m.rasi.as_ref()),
        ];
        for (marker, v) in named {
            if v.is_some_and(|v| !finite(v)) {
                return Err(ReferenceError::NonFiniteMarker { frame, marker });
            }
        }
    }
    Ok(())
}

/// The unit horizontal "left" direction of the body, or `None` when no frame
/// has both pelvis markers.
fn heading(
    markers: &[MarkerFrame],
    labels: &[Option<Posture>],
) -> Result<Option<Vector3<f64>>, ReferenceError> {
    let horizontal_left = |m: &MarkerFrame| {
        let d = m.lasi? - m.rasi?;
        Some(Vector3::new(d.x, d.y, 0.0))
    };
    let average = |upright_only: bool| {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for (m, label) in markers.iter().zip(labels) {
            if upright_only && *label != Some(Posture::Upright) {
                continue;
            }
            if let Some(d) = horizontal_left(m) {
                sum += d;
                n += 1;
            }
        }
        (n > 0).then(|| (sum / n as f64, n))
    };
    let Some((mean, frames)) = average(true).or_else(|| average(false)) else {
        return Ok(None);
    };
    let length_mm = mean.norm();
    if !length_mm.is_finite() || length_mm < MIN_HEADING_MM {
        return Err(ReferenceError::DegenerateHeading { frames, length_mm });
    }
    Ok(Some(mean / length_mm))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// A subject facing `heading_deg` (from lab X towards lab Y), trunk 450 mm
    /// long at the given pitch and roll, pelvis 240 mm wide and level.
    fn subject(heading_deg: f64, pitch_deg: f64, roll_deg: f64) -> MarkerFrame {
        let (s, c) = heading_deg.to_radians().sin_cos();
        let f = Vector3::new(c, s, 0.0);
        let l = Vector3::new(-s, c, 0.0);
        let z = Vector3::z();
        // A direction whose angles in the (f, l, z) planes are exactly
        // (pitch, roll): tan p = v·f / v·z and tan r = v·l / v·z.
        let dir = f * pitch_deg.to_radians().tan() + l * roll_deg.to_radians().tan() + z;
        let sacr = Vector3::new(1200.0, -350.0, 1000.0);
        MarkerFrame {
            c7: sacr + dir.normalize() * 450.0,
            sacr,
            lasi: Some(sacr + f * 60.0 + l * 120.0),
            rasi: Some(sacr + f * 60.0 - l * 120.0),
        }
    }

    fn assert_angles(a: TrunkAngles, pitch: f64, roll: f64) {
        assert_relative_eq!(a.pitch.0, pitch, epsilon = 1e-9);
        assert_relative_eq!(a.roll.0, roll, epsilon = 1e-9);
    }

    #[test]
    fn recovers_tilt_in_a_rotated_lab() {
        let heading = 137.0;
        let truth = [
            (0.0, 0.0),
            (35.0, 0.0),
            (-20.0, 5.0),
            (10.0, -25.0),
            (0.0, 30.0),
        ];
        let markers: Vec<_> = truth.iter().map(|&(p, r)| subject(heading, p, r)).collect();
        let labels = [
            Some(Posture::Upright),
            Some(Posture::Flexion),
            Some(Posture::Extension),
            Some(Posture::Right),
            Some(Posture::Left),
        ];
        let angles = reference_from_markers(&markers, &labels).unwrap();
        for (a, &(p, r)) in angles.iter().zip(&truth) {
            assert_angles(*a, p, r);
        }
    }

    #[test]
    fn falls_back_to_lab_axes_without_pelvis_markers() {
        // Facing lab X, so the lab axes are the body axes.
        let mut markers = vec![subject(0.0, 12.0, -7.0), subject(0.0, -3.0, 18.0)];
        for m in &mut markers {
            m.lasi = None;
            m.rasi = None;
        }
        let angles = reference_from_markers(&markers, &[None, None]).unwrap();
        assert_angles(angles[0], 12.0, -7.0);
        assert_angles(angles[1], -3.0, 18.0);

        // Facing lab Y without pelvis markers: the angles are still measured
        // against lab X and Y, so a forward lean towards lab Y reads as left
        // bending.
        let mut m = subject(90.0, 20.0, 0.0);
        m.lasi = None;
        let a = reference_from_markers(&[m], &[None]).unwrap();
        assert_angles(a[0], 0.0, 20.0);
    }

    #[test]
    fn flexion_and_left_bending_are_positive() {
        let sacr = Vector3::new(0.0, 0.0, 1000.0);
        let lasi = Some(Vector3::new(0.0, 120.0, 1000.0)); // left is lab +Y
        let rasi = Some(Vector3::new(0.0, -120.0, 1000.0));
        let frame = |c7: Vector3<f64>| MarkerFrame {
            c7,
            sacr,
            lasi,
            rasi,
        };
        let forward = frame(Vector3::new(100.0, 0.0, 1400.0));
        let left = frame(Vector3::new(0.0, 100.0, 1400.0));
        let back_right = frame(Vector3::new(-100.0, -100.0, 1400.0));
        let a = reference_from_markers(&[forward, left, back_right], &[None; 3]).unwrap();
        assert!(a[0].pitch.0 > 0.0 && a[0].roll.0.abs() < 1e-12);
        assert!(a[1].roll.0 > 0.0 && a[1].pitch.0.abs() < 1e-12);
        assert!(a[2].pitch.0 < 0.0 && a[2].roll.0 < 0.0);
    }

    #[test]
    fn heading_comes_from_upright_frames_only() {
        // Upright frames face 30°; the flexion frame's pelvis is twisted to
        // 75°, which must not move the planes the angles are measured in.
        let mut twisted = subject(75.0, 0.0, 0.0);
        let straight = subject(30.0, 25.0, 0.0);
        twisted.c7 = straight.c7;
        twisted.sacr = straight.sacr;
        let markers = [subject(30.0, 0.0, 0.0), twisted, subject(30.0, 0.0, 0.0)];
        let labels = [
            Some(Posture::Upright),
            Some(Posture::Flexion),
            Some(Posture::Upright),
        ];
        let a = reference_from_markers(&markers, &labels).unwrap();
        assert_angles(a[1], 25.0, 0.0);
    }

    #[test]
    fn heading_averages_all_frames_when_none_is_upright() {
        // Pelvis at 20° and 40°: the average points at 30°.
        let mut a = subject(30.0, 15.0, -10.0);
        let mut b = a;
        let (pa, pb) = (subject(20.0, 0.0, 0.0), subject(40.0, 0.0, 0.0));
        (a.lasi, a.rasi) = (pa.lasi, pa.rasi);
        (b.lasi, b.rasi) = (pb.lasi, pb.rasi);
        let labels = [Some(Posture::Flexion), None];
        let out = reference_from_markers(&[a, b], &labels).unwrap();
        assert_angles(out[0], 15.0, -10.0);
        assert_angles(out[1], 15.0, -10.0);
    }

    #[test]
    fn frames_missing_one_pelvis_marker_do_not_count() {
        // The only upright frame lacks RASI, so the heading comes from the
        // other frames (facing 50°), not from lab X.
        let mut first = subject(50.0, 0.0, 0.0);
        first.rasi = None;
        let markers = [first, subject(50.0, 10.0, 5.0)];
        let labels = [Some(Posture::Upright), Some(Posture::Flexion)];
        let a = reference_from_markers(&markers, &labels).unwrap();
        assert_angles(a[1], 10.0, 5.0);
    }

    #[test]
    fn reports_errors() {
        let m = subject(0.0, 0.0, 0.0);
        assert_eq!(
            reference_from_markers(&[m, m], &[None]),
            Err(ReferenceError::LengthMismatch {
                markers: 2,
                labels: 1
            })
        );

        // Pelvis markers stacked vertically: no horizontal direction.
        let mut stacked = m;
        stacked.lasi = Some(m.sacr + Vector3::new(0.0, 0.0, 50.0));
        stacked.rasi = Some(m.sacr);
        assert!(matches!(
            reference_from_markers(&[stacked], &[Some(Posture::Upright)]),
            Err(ReferenceError::DegenerateHeading { frames: 1, .. })
        ));

        let mut gap = m;
        gap.c7.y = f64::NAN;
        assert_eq!(
            reference_from_markers(&[m, m, gap], &[None; 3]),
            Err(ReferenceError::NonFiniteMarker {
                frame: 2,
                marker: "C7"
            })
        );
        let mut bad_pelvis = m;
        bad_pelvis.lasi = Some(Vector3::new(f64::INFINITY, 0.0, 0.0));
        assert_eq!(
            reference_from_markers(&[bad_pelvis], &[None]),
            Err(ReferenceError::NonFiniteMarker {
                frame: 0,
                marker: "LASI"
            })
        );
    }
}
