//! Fuzzing what UploadSession and Fuse do with the messages they decode,
//! proptest-driven (no nightly toolchain for cargo-fuzz here). The cases run
//! the API's own functions: [`upload_header`], [`UploadFrames`] and
//! [`fuse_readings`], then the engine's [`Fuser`] as a Fuse stream does.
//!
//! * Random bytes decoded with prost as upload and Fuse messages.
//! * Structured hostile uploads: NaN, ±inf, huge, subnormal and
//!   just-past-16 g values, NaN/inf/backwards/duplicate times, wrong accel
//!   lengths, unknown labels, non-finite references, headers sent twice,
//!   empty messages, commits that are missing, early, repeated or with
//!   wrong, negative or huge counts, and sessions past `max_session_frames`.
//! * Structured hostile Fuse frames, fused with a real calibration.
//!
//! Nothing may panic. An accepted upload must be exactly the committed
//! frames, bit for bit, and satisfy the session contract (finite,
//! non-decreasing times; each reading three values within ±16 g or three
//! NaN; finite references; the recipient's sensor count; 1 to
//! `max_session_frames` frames); and it must be accepted exactly when an
//! independent statement of that contract says so. A refusal is one line
//! naming a field or limit with the right code. An accepted Fuse frame has
//! the right length, values within ±16 g or NaN, a finite time no earlier
//! than the last, and a fused estimate (if any) that is finite.
//!
//! The default case counts keep this under a few seconds in CI;
//! `PROPTEST_CASES=20000 cargo test --release -p trunkcal-server --lib
//! decode::fuzz` runs a longer campaign.

use proptest::prelude::*;
use proptest::test_runner::Config;
use prost::Message;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::upload_session_request::Part;

use super::{UploadFrames, fuse_readings, upload_header};
use crate::api::error::ApiError;
use trunkcal_engine::calibration::{CalibrationOptions, calibrate};
use trunkcal_engine::fusion::{Fuser, FusionKind, MAX_SENSORS, StreamState};
use trunkcal_engine::session::{Posture, Session};
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_proto::wire::MAX_ABS_ACCEL_G;

fn cases(default: u32) -> Config {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    Config {
        cases,
        // A failure is turned into a named regression test below instead.
        failure_persistence: None,
        ..Config::default()
    }
}

// ---------------------------------------------------------------------------
// Generators

/// Any double, weighted towards the interesting ones for an accelerometer.
fn hostile() -> impl Strategy<Value = f64> {
    use prop::num::f64::{ANY, INFINITE, NEGATIVE, NORMAL, POSITIVE, QUIET_NAN, SUBNORMAL, ZERO};
    prop_oneof![
        6 => -2.0f64..2.0,
        2 => -16.0f64..=16.0,
        1 => ANY,
        1 => POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO | INFINITE | QUIET_NAN,
        2 => prop::sample::select(vec![
            f64::NAN,
            -f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            16.0,
            -16.0,
            16.000000000000004,
            -16.000000000000004,
            f64::MAX,
            f64::MIN,
            5e-324,
            -0.0,
            1e300,
        ]),
    ]
}

/// A reading: mostly three ordinary values, sometimes a dropout or a mix.
fn reading() -> impl Strategy<Value = [f64; 3]> {
    prop_oneof![
        6 => prop::array::uniform3(-2.0f64..2.0),
        1 => Just([f64::NAN; 3]),
        3 => prop::array::uniform3(hostile()),
    ]
}

/// Seconds since the previous frame: mostly forward, sometimes the same
/// time, backwards, or not a number.
fn time_step() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => Just(0.01),
        2 => Just(0.0),
        1 => -1.0f64..-1e-9,
        1 => Just(-5e-324),
        1 => hostile(),
    ]
}

fn label() -> impl Strategy<Value = String> {
    prop_oneof![
        6 => Just(String::new()),
        3 => prop::sample::select(Posture::ALL.to_vec()).prop_map(|p| p.as_str().to_string()),
        1 => prop::sample::select(vec!["Upright", "upright ", "tilt", "\u{0}", "ü"])
            .prop_map(String::from),
        1 => ".{0,8}",
    ]
}

fn reference() -> impl Strategy<Value = Option<f64>> {
    prop_oneof![
        3 => Just(None),
        3 => (-90.0f64..90.0).prop_map(Some),
        1 => hostile().prop_map(Some),
    ]
}

/// A frame for `sensors` sensors, its time a step from the previous one
/// (applied by [`frames`]); now and then with the wrong number of values.
fn frame(sensors: usize) -> impl Strategy<Value = (f64, pb::Frame)> {
    (
        time_step(),
        any::<u32>().prop_map(|t| t % 4),
        label(),
        reference(),
        reference(),
        prop::collection::vec(reading(), sensors),
        prop_oneof![12 => Just(0i32), 1 => -3i32..3],
    )
        .prop_map(|(dt, trial, label, ref_pitch, ref_roll, readings, skew)| {
            let mut accel: Vec<f64> = readings.into_iter().flatten().collect();
            match skew {
                s if s < 0 => accel.truncate(accel.len().saturating_sub(s.unsigned_abs() as usize)),
                s => accel.extend(std::iter::repeat_n(0.5, s as usize)),
            }
            let f = pb::Frame {
                t: 0.0,
                trial,
                label,
                ref_pitch,
                ref_roll,
                accel,
            };
            (dt, f)
        })
}

fn frames(sensors: usize, max: usize) -> impl Strategy<Value = Vec<pb::Frame>> {
    (
        prop_oneof![4 => Just(0.0), 1 => hostile()],
        prop::collection::vec(frame(sensors), 0..max),
    )
        .prop_map(|(t0, steps)| {
            let mut t = t0;
            steps
                .into_iter()
                .map(|(dt, mut f)| {
                    // A non-finite step is the time itself, not a step.
                    t = if dt.is_finite() { t + dt } else { dt };
                    f.t = t;
                    f
                })
                .collect()
        })
}

/// How the stream after the header goes wrong, if it does.
#[derive(Debug, Clone)]
enum Ending {
    /// UploadEnd with the true count, last.
    Commit,
    /// UploadEnd with this count instead.
    Count(i64),
    /// No UploadEnd at all.
    Missing,
    /// UploadEnd, then another message.
    Trailing(Box<pb::UploadSessionRequest>),
    /// A stray message (a second header, an empty part) before the commit.
    Stray(Box<pb::UploadSessionRequest>),
}

fn ending() -> impl Strategy<Value = Ending> {
    let stray = prop_oneof![
        Just(pb::UploadSessionRequest { part: None }),
        Just(pb::UploadSessionRequest {
            part: Some(Part::Header(pb::SessionHeader::default())),
        }),
        Just(pb::UploadSessionRequest {
            part: Some(Part::End(pb::UploadEnd { frame_count: 0 })),
        }),
        Just(pb::UploadSessionRequest {
            part: Some(Part::Chunk(pb::FrameChunk::default())),
        }),
    ];
    prop_oneof![
        8 => Just(Ending::Commit),
        1 => prop_oneof![
            Just(-1i64),
            Just(0i64),
            Just(i64::MAX),
            Just(i64::MIN),
            0i64..300
        ]
        .prop_map(Ending::Count),
        1 => Just(Ending::Missing),
        1 => stray.clone().prop_map(|m| Ending::Trailing(Box::new(m))),
        1 => stray.prop_map(|m| Ending::Stray(Box::new(m))),
    ]
}

#[derive(Debug, Clone)]
struct Upload {
    sensors: Vec<String>,
    max_frames: usize,
    frames: Vec<pb::Frame>,
    chunks: Vec<usize>,
    ending: Ending,
}

fn upload() -> impl Strategy<Value = Upload> {
    (1usize..=MAX_SENSORS)
        .prop_flat_map(|n| {
            (
                Just((0..n).map(|i| format!("s{i}")).collect::<Vec<_>>()),
                prop_oneof![3 => Just(usize::MAX), 1 => 1usize..60],
                frames(n, 60),
                prop::collection::vec(0usize..20, 1..8),
                ending(),
            )
        })
        .prop_map(|(sensors, max_frames, frames, chunks, ending)| Upload {
            sensors,
            max_frames,
            frames,
            chunks,
            ending,
        })
}

impl Upload {
    /// The messages after the header: the frames in chunks of the given
    /// sizes (cycled; a 0 adds an empty chunk), then the ending.
    fn messages(&self) -> Vec<pb::UploadSessionRequest> {
        let mut out = Vec::new();
        let mut rest = &self.frames[..];
        let mut sizes = self.chunks.iter().cycle();
        while !rest.is_empty() {
            let size = *sizes.next().unwrap();
            if size == 0 {
                out.push(pb::UploadSessionRequest {
                    part: Some(Part::Chunk(pb::FrameChunk::default())),
                });
            }
            let k = size.clamp(1, rest.len());
            out.push(pb::UploadSessionRequest {
                part: Some(Part::Chunk(pb::FrameChunk {
                    frames: rest[..k].to_vec(),
                })),
            });
            rest = &rest[k..];
        }
        let end = |n: i64| pb::UploadSessionRequest {
            part: Some(Part::End(pb::UploadEnd { frame_count: n })),
        };
        let count = self.frames.len() as i64;
        match &self.ending {
            Ending::Commit => out.push(end(count)),
            Ending::Count(n) => out.push(end(*n)),
            Ending::Missing => {}
            Ending::Trailing(m) => {
                out.push(end(count));
                out.push((**m).clone());
            }
            Ending::Stray(m) => {
                out.push((**m).clone());
                out.push(end(count));
            }
        }
        out
    }

    /// The session contract, stated independently of the code under test.
    fn valid(&self) -> bool {
        let n = self.sensors.len();
        let frame_ok = |f: &pb::Frame| {
            f.accel.len() == 3 * n
                && f.t.is_finite()
                && Posture::parse_label(&f.label).is_ok()
                && [f.ref_pitch, f.ref_roll]
                    .iter()
                    .all(|r| r.is_none_or(f64::is_finite))
                && f.accel.chunks(3).all(|c| {
                    c.iter().all(|v| v.is_nan())
                        || c.iter().all(|v| v.is_finite() && v.abs() <= 16.0)
                })
        };
        let ending_ok = match &self.ending {
            Ending::Commit => true,
            Ending::Count(c) => *c == self.frames.len() as i64,
            Ending::Stray(m) => {
                // Only an empty chunk is harmless before the commit.
                matches!(&m.part, Some(Part::Chunk(c)) if c.frames.is_empty())
            }
            Ending::Missing | Ending::Trailing(_) => false,
        };
        ending_ok
            && !self.frames.is_empty()
            && self.frames.len() <= self.max_frames
            && self.frames.iter().all(frame_ok)
            && self.frames.windows(2).all(|w| w[1].t >= w[0].t)
    }
}

// ---------------------------------------------------------------------------
// Checks

fn header_for(sensors: &[String]) -> pb::SessionHeader {
    pb::SessionHeader {
        parent: "recipients/fuzz".into(),
        kind: pb::SessionKind::Wear as i32,
        sample_rate_hz: 100.0,
        sensors: sensors.to_vec(),
        recorded_at: None,
        notes: String::new(),
        request_id: String::new(),
    }
}

/// What a refusal must look like: a code the API uses for bad input or a
/// limit, and one printable line naming what is wrong.
fn check_refusal(s: &ApiError) {
    assert!(
        matches!(
            s,
            ApiError::InvalidArgument { .. }
                | ApiError::ResourceExhausted(_)
                | ApiError::Aborted(_)
        ),
        "{s:?}"
    );
    let m = s.to_string();
    let (field, why) = m.split_once(": ").unwrap_or_else(|| panic!("{m:?}"));
    assert!(!field.is_empty() && !why.is_empty(), "{m:?}");
    assert!(!m.contains('\n'), "{m:?}");
}

/// Runs the messages through the API's upload path; every refusal is
/// checked, an accepted session is returned.
fn run_upload(
    sensors: &[String],
    max_frames: usize,
    msgs: impl IntoIterator<Item = pb::UploadSessionRequest>,
) -> Option<Session> {
    let mut up = UploadFrames::new(sensors.to_vec(), max_frames);
    for m in msgs {
        if let Err(s) = up.push(m) {
            check_refusal(&s);
            return None;
        }
    }
    match up.finish() {
        Ok(s) => Some(s),
        Err(s) => {
            check_refusal(&s);
            None
        }
    }
}

/// The contract of an accepted session, and that it is exactly `sent`.
fn check_session(s: &Session, sensors: &[String], max_frames: usize, sent: &[pb::Frame]) {
    assert_eq!(s.sensors(), sensors);
    assert!(!s.is_empty() && s.len() <= max_frames);
    assert_eq!(s.len(), sent.len());
    let mut previous = f64::NEG_INFINITY;
    for (i, f) in sent.iter().enumerate() {
        let t = s.t(i);
        assert!(
            t.is_finite() && t >= previous,
            "frame {i}: t {t} after {previous}"
        );
        previous = t;
        assert_eq!(t.to_bits(), f.t.to_bits());
        assert_eq!(s.trial(i), f.trial);
        assert_eq!(
            s.label(i).map(|p| p.as_str()).unwrap_or(""),
            f.label.as_str()
        );
        for (got, want) in [(s.ref_pitch(i), f.ref_pitch), (s.ref_roll(i), f.ref_roll)] {
            assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits));
            assert!(got.is_none_or(f64::is_finite));
        }
        let readings = s.frame_readings(i);
        assert_eq!(readings.len(), sensors.len());
        for (k, r) in readings.iter().enumerate() {
            let v = [r.x, r.y, r.z];
            assert!(
                v.iter().all(|x| x.is_nan())
                    || v.iter()
                        .all(|x| x.is_finite() && x.abs() <= MAX_ABS_ACCEL_G),
                "frame {i} sensor {k}: {v:?}"
            );
            for (j, x) in v.iter().enumerate() {
                assert_eq!(x.to_bits(), f.accel[3 * k + j].to_bits());
            }
        }
    }
}

/// The frames the chunks among `msgs` carry, in order.
fn chunked_frames(msgs: &[pb::UploadSessionRequest]) -> Vec<pb::Frame> {
    msgs.iter()
        .filter_map(|m| match &m.part {
            Some(Part::Chunk(c)) => Some(c.frames.clone()),
            _ => None,
        })
        .flatten()
        .collect()
}

/// A calibration of the default simulated recipient (6 sensors), compiled.
fn fuser() -> &'static (Vec<String>, Fuser) {
    static FUSER: std::sync::OnceLock<(Vec<String>, Fuser)> = std::sync::OnceLock::new();
    FUSER.get_or_init(|| {
        let sim = simulate(&SimConfig::default()).unwrap();
        let cal = calibrate(&sim.mocap, &CalibrationOptions::default()).unwrap();
        (sim.mocap.sensors().to_vec(), cal.fuser().unwrap())
    })
}

/// Runs Fuse frames as a stream does: each checked, accepted ones fused.
/// With `fuser`, `sensors` must be its sensor count.
fn run_fuse(frames: &[pb::FuseFrame], sensors: usize, fuser: Option<&Fuser>) -> usize {
    let mut last_t = f64::NEG_INFINITY;
    let mut state = StreamState::default();
    let mut accepted = 0;
    for f in frames {
        match fuse_readings(f, sensors, last_t) {
            Ok(readings) => {
                assert!(f.t.is_finite() && f.t >= last_t, "{} after {last_t}", f.t);
                assert_eq!(f.accel.len(), 3 * sensors);
                assert!(sensors <= MAX_SENSORS);
                for v in &f.accel {
                    assert!(v.is_nan() || v.abs() <= MAX_ABS_ACCEL_G, "{v}");
                }
                for (k, c) in f.accel.chunks_exact(3).enumerate() {
                    let r = readings[k];
                    assert_eq!(
                        [r.x, r.y, r.z].map(f64::to_bits),
                        [c[0], c[1], c[2]].map(f64::to_bits)
                    );
                }
                last_t = f.t;
                accepted += 1;
                if let Some(fuser) = fuser {
                    let fused = fuser.fuse(f.t, &readings[..sensors], &mut state);
                    assert!(fused.used.indices().all(|k| k < sensors));
                    for kind in FusionKind::ALL {
                        if let Some(e) = fused.estimate(kind) {
                            assert!(e.pitch.0.is_finite() && e.roll.0.is_finite(), "{e:?}");
                        }
                    }
                }
            }
            Err(e) => {
                let (field, why) = e.split_once(": ").unwrap_or_else(|| panic!("{e:?}"));
                assert!(
                    !field.is_empty() && !why.is_empty() && !e.contains('\n'),
                    "{e:?}"
                );
            }
        }
    }
    accepted
}

fn fuse_frames(sensors: usize) -> impl Strategy<Value = Vec<pb::FuseFrame>> {
    frames(sensors, 80).prop_map(|fs| {
        fs.into_iter()
            .map(|f| pb::FuseFrame {
                t: f.t,
                accel: f.accel,
            })
            .collect()
    })
}

// ---------------------------------------------------------------------------
// Properties

proptest! {
    #![proptest_config(cases(1000))]

    #[test]
    fn structured_uploads_are_accepted_exactly_when_valid(u in upload()) {
        let got = run_upload(&u.sensors, u.max_frames, u.messages());
        if let Some(s) = &got {
            check_session(s, &u.sensors, u.max_frames, &u.frames);
        }
        prop_assert_eq!(got.is_some(), u.valid(), "{:?}", u);
    }

    #[test]
    fn fuse_frames_are_checked_and_fused_without_panics(fs in fuse_frames(6)) {
        let (sensors, f) = fuser();
        run_fuse(&fs, sensors.len(), Some(f));
    }

    #[test]
    fn fuse_frames_for_any_sensor_count(n in 0usize..20, fs in (0usize..20).prop_flat_map(fuse_frames)) {
        run_fuse(&fs, n, None);
    }

    #[test]
    fn random_bytes_decode_into_refusals_or_valid_frames(
        header_bytes in prop::collection::vec(any::<u8>(), 0..64),
        bodies in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..512), 0..6),
        n in 1usize..=MAX_SENSORS,
    ) {
        // As the first message of an upload.
        if let Ok(first) = pb::UploadSessionRequest::decode(&header_bytes[..]) {
            if let Err(s) = upload_header(Some(first)) {
                check_refusal(&s);
            }
        }
        // As the messages after a good header.
        let sensors: Vec<String> = (0..n).map(|i| format!("s{i}")).collect();
        let msgs: Vec<pb::UploadSessionRequest> = bodies
            .iter()
            .filter_map(|b| pb::UploadSessionRequest::decode(&b[..]).ok())
            .collect();
        let sent = chunked_frames(&msgs);
        if let Some(s) = run_upload(&sensors, usize::MAX, msgs) {
            check_session(&s, &sensors, usize::MAX, &sent);
        }
        // As Fuse messages.
        for b in &bodies {
            if let Ok(pb::FuseRequest { msg: Some(pb::fuse_request::Msg::Batch(batch)) }) =
                pb::FuseRequest::decode(&b[..])
            {
                run_fuse(&batch.frames, n, None);
            }
        }
    }

    #[test]
    fn encoded_uploads_with_flipped_bytes(u in upload(), flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6)) {
        // A valid-ish upload on the wire, damaged, decoded: whatever survives
        // decoding is held to the same contract.
        let mut msgs = Vec::new();
        for m in u.messages() {
            let mut bytes = m.encode_to_vec();
            for (i, x) in &flips {
                if !bytes.is_empty() {
                    let i = i.index(bytes.len());
                    bytes[i] ^= x;
                }
            }
            if let Ok(m) = pb::UploadSessionRequest::decode(&bytes[..]) {
                msgs.push(m);
            }
        }
        let sent = chunked_frames(&msgs);
        if let Some(s) = run_upload(&u.sensors, u.max_frames, msgs) {
            check_session(&s, &u.sensors, u.max_frames, &sent);
        }
    }
}

/// The minimal case the Fuse property found (74 989 cases into a 100 000-case
/// run): a sensor seen again 6e-309 s later made the rate smoother divide by
/// a subnormal step, and the gain model's fused angle came out -inf, flagged
/// as an estimate. Fixed in `StreamState::update` (`MIN_RATE_STEP_S`).
#[test]
fn regression_a_subnormal_time_step_gave_an_infinite_fused_angle() {
    let mut z = [0.0; 18];
    let mut frames = Vec::new();
    z[5] = 1.146526821932494;
    frames.push(pb::FuseFrame {
        t: -5e-324,
        accel: z.to_vec(),
    });
    z[5] = 0.0;
    frames.push(pb::FuseFrame {
        t: 6.217495280438097e-309,
        accel: z.to_vec(),
    });
    z[4] = -0.730075976669681;
    frames.push(pb::FuseFrame {
        t: 6.217495280438097e-309,
        accel: z.to_vec(),
    });
    let (sensors, f) = fuser();
    assert_eq!(sensors.len(), 6);
    assert_eq!(run_fuse(&frames, 6, Some(f)), 3);
}

#[test]
fn the_upload_header_is_checked_field_by_field() {
    let sensors = vec!["s1".to_string()];
    let good = header_for(&sensors);
    let first = |h: pb::SessionHeader| {
        Some(pb::UploadSessionRequest {
            part: Some(Part::Header(h)),
        })
    };
    assert!(upload_header(first(good.clone())).is_ok());
    for (h, field) in [
        (
            pb::SessionHeader {
                parent: "recipients/../x".into(),
                ..good.clone()
            },
            "header.parent",
        ),
        (
            pb::SessionHeader {
                kind: 99,
                ..good.clone()
            },
            "header.kind",
        ),
        (
            pb::SessionHeader {
                sample_rate_hz: f64::NAN,
                ..good.clone()
            },
            "header.sample_rate_hz",
        ),
        (
            pb::SessionHeader {
                sample_rate_hz: -1.0,
                ..good.clone()
            },
            "header.sample_rate_hz",
        ),
        (
            pb::SessionHeader {
                recorded_at: Some(prost_types::Timestamp {
                    seconds: i64::MAX,
                    nanos: 0,
                }),
                ..good.clone()
            },
            "header.recorded_at",
        ),
    ] {
        let e = upload_header(first(h)).unwrap_err();
        assert!(matches!(e, ApiError::InvalidArgument { .. }), "{e:?}");
        assert!(e.to_string().starts_with(field), "{field}: {e:?}");
    }
    for m in [None, Some(pb::UploadSessionRequest { part: None })] {
        let e = upload_header(m).unwrap_err();
        assert!(e.to_string().starts_with("header:"), "{e:?}");
    }
}
