//! The binary frame codec of `session_chunks.bytes`: pure functions, no I/O.
//!
//! A chunk is `frame_count` fixed-size records, all little-endian:
//!
//! | bytes  | field                                                        |
//! |--------|--------------------------------------------------------------|
//! | 8      | `t`, f64                                                     |
//! | 4      | `trial`, u32                                                 |
//! | 1      | label: 0 none, 1..=5 in [`Posture::ALL`] order               |
//! | 1      | flags: bit 0 ref_pitch present, bit 1 ref_roll present       |
//! | 8      | ref_pitch, f64 (0.0 when absent)                             |
//! | 8      | ref_roll, f64 (0.0 when absent)                              |
//! | 24 × n | readings x, y, z as f64, sensors in the session's order      |
//!
//! Floats are written as their IEEE bits, so NaN dropouts (payload included),
//! -0.0 and subnormals come back bit for bit. The format is part of the schema:
//! changing it needs a migration that rewrites every chunk.

use std::ops::Range;

use nalgebra::Vector3;

use trunkcal_engine::session::{Posture, RawFrame, Session};

/// Frames per stored chunk (the last chunk of a session may hold fewer).
pub(crate) const CHUNK_FRAMES: usize = 4096;

/// Bytes of the fixed part of a frame, before the readings.
const HEADER_BYTES: usize = 8 + 4 + 1 + 1 + 8 + 8;
const FLAG_PITCH: u8 = 0b01;
const FLAG_ROLL: u8 = 0b10;

/// Bytes of one encoded frame with `n_sensors` readings.
pub(crate) fn frame_size(n_sensors: usize) -> usize {
    HEADER_BYTES + 24 * n_sensors
}

/// The frame ranges `0..4096, 4096..8192, …` covering `frames` frames.
pub(crate) fn chunk_ranges(frames: usize) -> impl Iterator<Item = Range<usize>> {
    (0..frames)
        .step_by(CHUNK_FRAMES)
        .map(move |start| start..(start + CHUNK_FRAMES).min(frames))
}

/// Why bytes do not decode to frames. Checksums are checked by the caller.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub(crate) enum CodecError {
    #[error("expected {expected} bytes ({frame_count} frames of {frame_size}), found {found}")]
    WrongLength {
        expected: usize,
        found: usize,
        frame_count: usize,
        frame_size: usize,
    },
    #[error("frame {frame}: label code {code} is not 0..=5")]
    BadLabel { frame: usize, code: u8 },
    #[error("frame {frame}: unknown flag bits {flags:#04x}")]
    BadFlags { frame: usize, flags: u8 },
}

fn label_code(label: Option<Posture>) -> u8 {
    match label {
        None => 0,
        Some(p) => {
            let i = Posture::ALL
                .iter()
                .position(|&q| q == p)
                .expect("Posture::ALL lists every posture");
            i as u8 + 1
        }
    }
}

/// Encodes frames `range` of `session`. Panics if the range is out of bounds
/// (a caller bug, not a data condition).
pub(crate) fn encode_chunk(session: &Session, range: Range<usize>) -> Vec<u8> {
    let n = session.sensor_count();
    let mut out = Vec::with_capacity(range.len() * frame_size(n));
    for i in range {
        out.extend_from_slice(&session.t(i).to_le_bytes());
        out.extend_from_slice(&session.trial(i).to_le_bytes());
        out.push(label_code(session.label(i)));
        let (pitch, roll) = (session.ref_pitch(i), session.ref_roll(i));
        let mut flags = 0;
        if pitch.is_some() {
            flags |= FLAG_PITCH;
        }
        if roll.is_some() {
            flags |= FLAG_ROLL;
        }
        out.push(flags);
        out.extend_from_slice(&pitch.unwrap_or(0.0).to_le_bytes());
        out.extend_from_slice(&roll.unwrap_or(0.0).to_le_bytes());
        for r in session.frame_readings(i) {
            for v in [r.x, r.y, r.z] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    out
}

/// A cursor over a byte slice whose length was checked up front.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.bytes.split_at(N);
        self.bytes = rest;
        head.try_into().expect("split_at returned N bytes")
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
}

/// Decodes `frame_count` frames of `n_sensors` readings each. The length is
/// checked before anything is read, so a truncated blob is an error, not a panic.
pub(crate) fn decode_chunk(
    bytes: &[u8],
    n_sensors: usize,
    frame_count: usize,
) -> Result<Vec<RawFrame>, CodecError> {
    let size = frame_size(n_sensors);
    let expected = frame_count.checked_mul(size);
    if expected != Some(bytes.len()) {
        return Err(CodecError::WrongLength {
            expected: expected.unwrap_or(usize::MAX),
            found: bytes.len(),
            frame_count,
            frame_size: size,
        });
    }
    let mut r = Reader { bytes };
    let mut frames = Vec::with_capacity(frame_count);
    for frame in 0..frame_count {
        let t = r.f64();
        let trial = r.u32();
        let code = r.u8();
        let label = match code {
            0 => None,
            1..=5 => Some(Posture::ALL[usize::from(code - 1)]),
            _ => return Err(CodecError::BadLabel { frame, code }),
        };
        let flags = r.u8();
        if flags & !(FLAG_PITCH | FLAG_ROLL) != 0 {
            return Err(CodecError::BadFlags { frame, flags });
        }
        let pitch = r.f64();
        let roll = r.f64();
        let readings = (0..n_sensors)
            .map(|_| Vector3::new(r.f64(), r.f64(), r.f64()))
            .collect();
        frames.push(RawFrame {
            t,
            trial,
            label,
            ref_pitch: (flags & FLAG_PITCH != 0).then_some(pitch),
            ref_roll: (flags & FLAG_ROLL != 0).then_some(roll),
            readings,
        });
    }
    Ok(frames)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Bit-level equality of two sessions (`PartialEq` says NaN != NaN).
    pub(crate) fn assert_bit_identical(a: &Session, b: &Session) {
        assert_eq!(a.sensors(), b.sensors());
        assert_eq!(a.len(), b.len());
        let bits = |v: Option<f64>| v.map(f64::to_bits);
        for i in 0..a.len() {
            assert_eq!(a.t(i).to_bits(), b.t(i).to_bits(), "t of frame {i}");
            assert_eq!(a.trial(i), b.trial(i), "trial of frame {i}");
            assert_eq!(a.label(i), b.label(i), "label of frame {i}");
            assert_eq!(bits(a.ref_pitch(i)), bits(b.ref_pitch(i)), "pitch {i}");
            assert_eq!(bits(a.ref_roll(i)), bits(b.ref_roll(i)), "roll {i}");
            for (k, (ra, rb)) in a
                .frame_readings(i)
                .iter()
                .zip(b.frame_readings(i))
                .enumerate()
            {
                for c in 0..3 {
                    assert_eq!(ra[c].to_bits(), rb[c].to_bits(), "frame {i} sensor {k}");
                }
            }
        }
    }

    /// A finite reading, or a dropout with an arbitrary NaN payload.
    fn reading() -> impl Strategy<Value = Vector3<f64>> {
        prop_oneof![
            3 => (any_finite(), any_finite(), any_finite()).prop_map(|(x, y, z)| Vector3::new(x, y, z)),
            1 => (0u64..(1 << 51), any::<bool>()).prop_map(|(payload, sign)| {
                // Quiet NaN with a chosen payload and sign.
                let bits = (u64::from(sign) << 63) | 0x7ff8_0000_0000_0000 | payload;
                let nan = f64::from_bits(bits);
                Vector3::new(nan, nan, nan)
            }),
        ]
    }

    fn any_finite() -> impl Strategy<Value = f64> {
        prop_oneof![
            Just(0.0),
            Just(-0.0),
            Just(f64::MIN_POSITIVE / 2.0),
            Just(f64::MAX),
            -1e6f64..1e6,
        ]
    }

    fn session() -> impl Strategy<Value = Session> {
        (1usize..4, 1usize..40).prop_flat_map(|(n, len)| {
            let frame = (
                0u32..=u32::MAX,
                0u8..=5,
                proptest::option::of(any_finite()),
                proptest::option::of(any_finite()),
                proptest::collection::vec(reading(), n),
                0.0f64..1.0,
            );
            proptest::collection::vec(frame, len).prop_map(move |rows| {
                let mut t = -3.0;
                let frames = rows
                    .into_iter()
                    .map(|(trial, code, ref_pitch, ref_roll, readings, dt)| {
                        t += dt;
                        RawFrame {
                            t,
                            trial,
                            label: code.checked_sub(1).map(|c| Posture::ALL[usize::from(c)]),
                            ref_pitch,
                            ref_roll,
                            readings,
                        }
                    })
                    .collect();
                let sensors = (0..n).map(|k| format!("s{k}")).collect();
                Session::new(sensors, frames).expect("generated frames are valid")
            })
        })
    }

    proptest! {
        #[test]
        fn round_trip_is_bit_exact(s in session(), split in 0usize..40) {
            let split = split.min(s.len());
            // Encode in two pieces, as chunking does, then rebuild.
            let mut frames = Vec::new();
            for range in [0..split, split..s.len()] {
                let count = range.len();
                let bytes = encode_chunk(&s, range);
                prop_assert_eq!(bytes.len(), count * frame_size(s.sensor_count()));
                frames.extend(decode_chunk(&bytes, s.sensor_count(), count).unwrap());
            }
            let back = Session::new(s.sensors().to_vec(), frames).unwrap();
            assert_bit_identical(&s, &back);
        }

        #[test]
        fn wrong_lengths_are_rejected(s in session(), cut in 1usize..30) {
            let bytes = encode_chunk(&s, 0..s.len());
            let short = &bytes[..bytes.len().saturating_sub(cut)];
            let is_wrong_length = matches!(
                decode_chunk(short, s.sensor_count(), s.len()),
                Err(CodecError::WrongLength { .. })
            );
            prop_assert!(is_wrong_length);
        }
    }

    #[test]
    fn frame_layout_is_as_documented() {
        let s = Session::new(
            vec!["a".into()],
            vec![RawFrame {
                t: 1.5,
                trial: 7,
                label: Some(Posture::Left),
                ref_pitch: None,
                ref_roll: Some(-0.0),
                readings: vec![Vector3::new(1.0, 2.0, 3.0)],
            }],
        )
        .unwrap();
        let b = encode_chunk(&s, 0..1);
        assert_eq!(b.len(), 54);
        assert_eq!(&b[0..8], &1.5f64.to_le_bytes());
        assert_eq!(&b[8..12], &7u32.to_le_bytes());
        assert_eq!(b[12], 5, "left is the fifth posture");
        assert_eq!(b[13], FLAG_ROLL);
        assert_eq!(&b[22..30], &(-0.0f64).to_le_bytes());
        assert_eq!(&b[46..54], &3.0f64.to_le_bytes());
    }

    #[test]
    fn bad_label_and_flags_are_rejected() {
        let s = Session::new(
            vec!["a".into()],
            vec![RawFrame {
                t: 0.0,
                trial: 0,
                label: None,
                ref_pitch: None,
                ref_roll: None,
                readings: vec![Vector3::new(0.0, 0.0, 1.0)],
            }],
        )
        .unwrap();
        let mut b = encode_chunk(&s, 0..1);
        b[12] = 6;
        assert_eq!(
            decode_chunk(&b, 1, 1),
            Err(CodecError::BadLabel { frame: 0, code: 6 })
        );
        b[12] = 0;
        b[13] = 4;
        assert_eq!(
            decode_chunk(&b, 1, 1),
            Err(CodecError::BadFlags { frame: 0, flags: 4 })
        );
    }

    #[test]
    fn chunk_ranges_cover_exactly() {
        let r: Vec<_> = chunk_ranges(2 * CHUNK_FRAMES + 1).collect();
        assert_eq!(
            r,
            vec![
                0..CHUNK_FRAMES,
                CHUNK_FRAMES..2 * CHUNK_FRAMES,
                2 * CHUNK_FRAMES..2 * CHUNK_FRAMES + 1
            ]
        );
        assert_eq!(chunk_ranges(0).count(), 0);
    }
}
