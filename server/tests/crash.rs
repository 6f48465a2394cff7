//! The `trunkcal-server` binary killed with SIGKILL in the middle of a fit:
//! after a restart the job is requeued and finishes exactly once, every
//! acknowledged write is there, and the database passes `integrity_check`.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tonic::transport::Channel;
use trunkcal_engine::simulate::{SimConfig, SimulatedRecipient, simulate};
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_service_client::CalibrationServiceClient;
use trunkcal_proto::v1::job_service_client::JobServiceClient;
use trunkcal_proto::v1::recipient_service_client::RecipientServiceClient;
use trunkcal_proto::v1::session_service_client::SessionServiceClient;
use trunkcal_proto::wire::frames_pb;
use trunkcal_server::store::Store;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The server on `db` (a SQLite path or a PostgreSQL URL) and `port`, one
/// worker, no authentication, `extra` flags after those; output to `log`.
fn spawn_on(db: &str, port: u16, log: &Path, extra: &[&str]) -> Child {
    let mut flags = vec!["--workers", "1", "--insecure-local"];
    flags.extend(extra);
    spawn_raw(db, port, log, &flags)
}

/// The server with `flags` only (none: it asks for tokens).
fn spawn_raw(db: &str, port: u16, log: &Path, flags: &[&str]) -> Child {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .unwrap();
    Command::new(env!("CARGO_BIN_EXE_trunkcal-server"))
        .args(["--db", db])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .args(flags)
        .env("RUST_LOG", "info")
        .stdout(Stdio::from(log.try_clone().unwrap()))
        .stderr(Stdio::from(log))
        .spawn()
        .expect("the server binary starts")
}

/// Runs `check` until it answers `Ok`, and returns that; panics naming
/// `what` and the last `Err` once `within` has passed. A local copy of the
/// e2e harness's `wait_until`: that crate depends on this one, so this
/// crate's tests cannot depend on it.
async fn wait_until<T>(
    within: Duration,
    what: &str,
    mut check: impl AsyncFnMut() -> Result<T, String>,
) -> T {
    let deadline = Instant::now() + within;
    loop {
        match check().await {
            Ok(v) => return v,
            Err(seen) if Instant::now() >= deadline => {
                panic!("waited {within:?} until {what}; last saw: {seen}")
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
}

/// A channel to the server on `port`, once the process accepts connections.
async fn connect(port: u16) -> Channel {
    let url = format!("http://127.0.0.1:{port}");
    wait_until(
        Duration::from_secs(30),
        "the server accepts connections",
        async || {
            let endpoint = Channel::from_shared(url.clone()).unwrap();
            endpoint.connect().await.map_err(|e| e.to_string())
        },
    )
    .await
}

/// A server process on a free port and a channel to it, once it accepts
/// connections.
struct Running {
    child: Child,
    ch: Channel,
}

impl Running {
    /// With [`spawn_on`]'s flags and `extra`.
    async fn start(db: &Path, log: &Path, extra: &[&str]) -> Running {
        let port = free_port();
        let child = spawn_on(db.to_str().unwrap(), port, log, extra);
        Running {
            child,
            ch: connect(port).await,
        }
    }

    /// With authentication on (tokens required).
    async fn start_secure(db: &Path, log: &Path) -> Running {
        let port = free_port();
        let child = spawn_raw(db.to_str().unwrap(), port, log, &[]);
        Running {
            child,
            ch: connect(port).await,
        }
    }

    /// SIGKILL (`Child::kill` on Unix), and the process reaped.
    fn kill(mut self) {
        self.child.kill().expect("SIGKILL");
        self.child.wait().unwrap();
    }
}

/// The database at `db` passes `integrity_check`, read apart from the server.
async fn assert_intact(db: &Path) {
    let store = Store::open(db).await.unwrap();
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
}

async fn create_recipient(ch: &Channel, code: &str, sensors: &[String]) -> pb::Recipient {
    RecipientServiceClient::new(ch.clone())
        .create_recipient(pb::CreateRecipientRequest {
            recipient: Some(pb::Recipient {
                external_code: code.into(),
                display_name: format!("Crash {code}"),
                sensors: sensors
                    .iter()
                    .map(|s| pb::Sensor {
                        name: s.clone(),
                        site: "trunk".into(),
                    })
                    .collect(),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
}

async fn job(ch: &Channel, name: &str) -> pb::Job {
    JobServiceClient::new(ch.clone())
        .get_job(pb::GetJobRequest { name: name.into() })
        .await
        .unwrap()
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_killed_mid_way_is_finished_exactly_once_after_restart() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("crash.db");
    let log = dir.path().join("server.log");
    let sim = simulate(&SimConfig {
        seed: 9,
        ..SimConfig::default()
    })
    .unwrap();
    let session = &sim.mocap;

    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let r = create_recipient(&ch, "CRASH-1", session.sensors()).await;
    let mut msgs = vec![pb::UploadSessionRequest {
        part: Some(pb::upload_session_request::Part::Header(
            pb::SessionHeader {
                parent: r.name.clone(),
                kind: pb::SessionKind::Mocap as i32,
                sample_rate_hz: 100.0,
                sensors: session.sensors().to_vec(),
                ..Default::default()
            },
        )),
    }];
    let frames = frames_pb(session);
    for c in frames.chunks(4096) {
        msgs.push(pb::UploadSessionRequest {
            part: Some(pb::upload_session_request::Part::Chunk(pb::FrameChunk {
                frames: c.to_vec(),
            })),
        });
    }
    msgs.push(pb::UploadSessionRequest {
        part: Some(pb::upload_session_request::Part::End(pb::UploadEnd {
            frame_count: frames.len() as i64,
        })),
    });
    let uploaded = SessionServiceClient::new(ch.clone())
        .upload_session(tokio_stream::iter(msgs))
        .await
        .expect("upload acknowledged")
        .into_inner();
    // The paper solver with enough starts that the fit takes seconds; with a
    // request id, so a retry after the kill can find it.
    let start = pb::StartCalibrationRequest {
        parent: r.name.clone(),
        spec: Some(pb::CalibrationSpec {
            training_session: uploaded.name.clone(),
            training_trials: "0-1".into(),
            method: pb::CalibrationMethod::Mocap as i32,
            solver: pb::Solver::Paper as i32,
            starts: 40,
            ..Default::default()
        }),
        request_id: "7d3c2a9e-5b1f-4c8d-9e0a-crash0000001".into(),
    };
    let started = CalibrationServiceClient::new(ch.clone())
        .start_calibration(start.clone())
        .await
        .unwrap()
        .into_inner();
    // Killed once the fit is under way: the worker has reported a stage
    // of the fit itself (rotations, then fusion), not merely its claim.
    wait_until(
        Duration::from_secs(60),
        "the fit is under way",
        async || {
            let j = job(&ch, &started.name).await;
            let fitting = matches!(j.stage.as_str(), "rotations" | "fusion");
            if j.state == pb::JobState::Running as i32 && fitting {
                Ok(())
            } else {
                Err(format!("{j:?}"))
            }
        },
    )
    .await;
    server.kill();
    drop(ch);

    // Restart on the same file: the job is requeued and finishes.
    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    // A client that lost the reply to the kill retries with the same id:
    // it gets the job the first call queued, not a second fit.
    let retried = CalibrationServiceClient::new(ch.clone())
        .start_calibration(start)
        .await
        .expect("the retry is answered")
        .into_inner();
    assert_eq!(
        retried.name, started.name,
        "the retry replays the first job"
    );
    let finished = wait_until(
        Duration::from_secs(300),
        "the requeued job finishes",
        async || {
            let j = job(&ch, &started.name).await;
            if j.done { Ok(j) } else { Err(format!("{j:?}")) }
        },
    )
    .await;
    assert_eq!(
        finished.state,
        pb::JobState::Succeeded as i32,
        "{finished:?}"
    );
    assert_eq!(
        finished.attempts, 2,
        "claimed once before the kill, once after"
    );
    assert!(!finished.cancel_requested, "a retry is not a cancel");
    let versions = CalibrationServiceClient::new(ch.clone())
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .calibrations;
    assert_eq!(versions.len(), 1, "exactly one version");
    assert_eq!(versions[0].job, started.name);
    let again = SessionServiceClient::new(ch.clone())
        .get_session(pb::GetSessionRequest {
            name: uploaded.name.clone(),
        })
        .await
        .expect("the acknowledged upload survived the kill")
        .into_inner();
    assert_eq!(again, uploaded);
    server.kill();

    assert_intact(&db).await;
    let log = std::fs::read_to_string(dir.path().join("server.log")).unwrap();
    assert!(
        log.contains("requeued"),
        "the restart says it requeued: {log}"
    );
}

fn with_token<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bootstrap_token_then_an_online_backup_restores() {
    use trunkcal_proto::v1::admin_service_client::AdminServiceClient;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("live.db");
    let log = dir.path().join("server.log");

    // The first admin token, offline: the secret alone on the last line.
    let out = Command::new(env!("CARGO_BIN_EXE_trunkcal-server"))
        .args(["token", "create", "--role", "admin", "--label", "first"])
        .args(["--db", db.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8(out.stdout).unwrap();
    let secret = stdout.lines().last().unwrap().to_string();
    assert!(
        secret.starts_with("tcal_") && secret.len() == 69,
        "{stdout:?}"
    );

    let server = Running::start_secure(&db, &log).await;
    let ch = server.ch.clone();
    let mut admin = AdminServiceClient::new(ch.clone());
    let refused = admin
        .list_clinics(pb::ListClinicsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unauthenticated);
    let clinic = admin
        .create_clinic(with_token(
            pb::CreateClinicRequest {
                clinic: Some(pb::Clinic {
                    display_name: "Backup clinic".into(),
                    ..Default::default()
                }),
            },
            &secret,
        ))
        .await
        .unwrap()
        .into_inner();

    // An online backup while the server runs.
    let copy = dir.path().join("copy.db");
    let out = Command::new(env!("CARGO_BIN_EXE_trunkcal-server"))
        .args(["backup", "--db", db.to_str().unwrap()])
        .args(["--out", copy.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let again = Command::new(env!("CARGO_BIN_EXE_trunkcal-server"))
        .args(["backup", "--db", db.to_str().unwrap()])
        .args(["--out", copy.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!again.status.success(), "a backup never overwrites");
    server.kill();

    // Restore: a server on the copy has the clinic, and the token works.
    let restored = Running::start_secure(&copy, &log).await;
    let ch = restored.ch.clone();
    let clinics = AdminServiceClient::new(ch)
        .list_clinics(with_token(pb::ListClinicsRequest::default(), &secret))
        .await
        .unwrap()
        .into_inner()
        .clinics;
    assert_eq!(clinics, vec![clinic]);
    restored.kill();
    assert_intact(&copy).await;
}

/// Frame `i` of a synthetic recording of `sensors` sensors: smooth motion
/// near 1 g, a dropout now and then, references on some frames.
fn synthetic_frame(i: usize, sensors: usize) -> pb::Frame {
    let x = i as f64 * 0.01;
    pb::Frame {
        t: x,
        trial: (i / 5000) as u32,
        label: String::new(),
        ref_pitch: (i % 3 == 0).then(|| 20.0 * (x * 0.3).sin()),
        ref_roll: (i % 3 == 0).then(|| 10.0 * (x * 0.2).cos()),
        accel: (0..sensors)
            .flat_map(|k| {
                if (i + k) % 97 == 0 {
                    [f64::NAN; 3]
                } else {
                    let a = x * 0.5 + k as f64;
                    [0.3 * a.sin(), 0.2 * a.cos(), 0.9 + 0.01 * (3.0 * a).sin()]
                }
            })
            .collect(),
    }
}

fn chunk_msg(frames: Vec<pb::Frame>) -> pb::UploadSessionRequest {
    pb::UploadSessionRequest {
        part: Some(pb::upload_session_request::Part::Chunk(pb::FrameChunk {
            frames,
        })),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_killed_mid_stream_leaves_no_partial_session() {
    use pb::upload_session_request::Part;
    const SENSORS: usize = 6;
    const LARGE: usize = 200_000;
    const CHUNK: usize = 2000;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("upload-crash.db");
    let log = dir.path().join("server.log");
    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let sensors: Vec<String> = (1..=SENSORS).map(|k| format!("s{k}")).collect();
    let r = create_recipient(&ch, "CRASH-UP", &sensors).await;
    let header = |notes: &str| pb::UploadSessionRequest {
        part: Some(Part::Header(pb::SessionHeader {
            parent: r.name.clone(),
            kind: pb::SessionKind::Wear as i32,
            sample_rate_hz: 100.0,
            sensors: sensors.clone(),
            notes: notes.into(),
            ..Default::default()
        })),
    };

    // One complete, acknowledged upload.
    let complete: Vec<pb::Frame> = (0..20_000).map(|i| synthetic_frame(i, SENSORS)).collect();
    let mut msgs = vec![header("complete")];
    msgs.extend(complete.chunks(CHUNK).map(|c| chunk_msg(c.to_vec())));
    msgs.push(pb::UploadSessionRequest {
        part: Some(Part::End(pb::UploadEnd {
            frame_count: complete.len() as i64,
        })),
    });
    let acknowledged = SessionServiceClient::new(ch.clone())
        .upload_session(tokio_stream::iter(msgs))
        .await
        .expect("the complete upload is acknowledged")
        .into_inner();

    // A large upload (200 000 frames × 6 sensors), killed after half of it
    // has gone: the channel holds at most one message, so once it is empty
    // the server has been reading the stream.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut sessions = SessionServiceClient::new(ch.clone());
    let large = tokio::spawn(async move {
        sessions
            .upload_session(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
    });
    tx.send(header("large")).await.unwrap();
    for start in (0..LARGE / 2).step_by(CHUNK) {
        let frames = (start..start + CHUNK)
            .map(|i| synthetic_frame(i, SENSORS))
            .collect();
        tx.send(chunk_msg(frames)).await.unwrap();
    }
    // Megabytes past any flow-control window: once the channel is empty the
    // server has been reading the stream, and is in the middle of it.
    wait_until(
        Duration::from_secs(10),
        "the server reads the stream",
        async || {
            if tx.capacity() == tx.max_capacity() {
                Ok(())
            } else {
                Err("a chunk still waits to be sent".to_string())
            }
        },
    )
    .await;
    server.kill();
    let refused = large.await.unwrap();
    assert!(refused.is_err(), "an upload cut off is not acknowledged");
    drop((tx, ch));

    // Restart on the same file: only the acknowledged session, bit for bit.
    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let mut sessions = SessionServiceClient::new(ch.clone());
    let listed = sessions
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(listed, vec![acknowledged.clone()], "no partial session");
    let mut stream = sessions
        .read_session_frames(pb::ReadSessionFramesRequest {
            name: acknowledged.name.clone(),
            chunk_frames: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut back = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        back.extend(m.frames);
    }
    assert_eq!(back.len(), complete.len());
    let bits = |f: &pb::Frame| {
        let mut v = vec![f.t.to_bits(), u64::from(f.trial)];
        v.extend([f.ref_pitch, f.ref_roll].map(|r| r.map(f64::to_bits).unwrap_or(1)));
        v.extend(f.accel.iter().map(|a| a.to_bits()));
        v
    };
    for (i, (a, b)) in back.iter().zip(&complete).enumerate() {
        assert_eq!(bits(a), bits(b), "frame {i}");
        assert_eq!(a.label, b.label);
    }
    server.kill();
    assert_intact(&db).await;
}

/// Uploads `session` (mocap) for a new recipient, fits it with the exact
/// solver and activates the version: a recipient a Fuse stream can open on.
async fn calibrated_recipient(
    ch: &Channel,
    code: &str,
    session: &trunkcal_engine::session::Session,
) -> pb::Recipient {
    use pb::upload_session_request::Part;
    let r = create_recipient(ch, code, session.sensors()).await;
    let mut msgs = vec![pb::UploadSessionRequest {
        part: Some(Part::Header(pb::SessionHeader {
            parent: r.name.clone(),
            kind: pb::SessionKind::Mocap as i32,
            sample_rate_hz: 100.0,
            sensors: session.sensors().to_vec(),
            ..Default::default()
        })),
    }];
    let frames = frames_pb(session);
    msgs.extend(frames.chunks(4096).map(|c| chunk_msg(c.to_vec())));
    msgs.push(pb::UploadSessionRequest {
        part: Some(Part::End(pb::UploadEnd {
            frame_count: frames.len() as i64,
        })),
    });
    let uploaded = SessionServiceClient::new(ch.clone())
        .upload_session(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let started = CalibrationServiceClient::new(ch.clone())
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: uploaded.name,
                training_trials: "0-1".into(),
                method: pb::CalibrationMethod::Mocap as i32,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let done = wait_until(Duration::from_secs(120), "the fit finishes", async || {
        let j = job(ch, &started.name).await;
        if j.done { Ok(j) } else { Err(format!("{j:?}")) }
    })
    .await;
    assert_eq!(done.state, pb::JobState::Succeeded as i32, "{done:?}");
    CalibrationServiceClient::new(ch.clone())
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: done.calibration,
            actor: "crash test".into(),
            ..Default::default()
        })
        .await
        .unwrap();
    r
}

/// Still-window evidence the drift monitor counts for `recipient`'s active
/// version: (recordings, still windows).
async fn drift_evidence(ch: &Channel, recipient: &str) -> (i32, i64) {
    use trunkcal_proto::v1::drift_service_client::DriftServiceClient;
    let report = DriftServiceClient::new(ch.clone())
        .get_drift_report(pb::GetDriftReportRequest {
            recipient: recipient.into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    (report.recordings, report.still_windows)
}

/// A Fuse stream of a recipient lying still: `seconds` of frames at 100 Hz,
/// in one-second batches, each sent once the previous one's reply is back.
/// Returns the stream's sender (kept open) and how many still windows the
/// engine's detector closes by each whole second of stream time.
async fn stream_still(
    ch: &Channel,
    open: pb::FuseOpen,
    still: &[f64],
    seconds: usize,
) -> (
    tokio::sync::mpsc::Sender<pb::FuseRequest>,
    tonic::Streaming<pb::FuseResponse>,
    Vec<usize>,
) {
    use pb::fuse_request::Msg;
    use trunkcal_engine::drift::{StillConfig, StillDetector};
    use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::FuseRequest {
        msg: Some(Msg::Open(open)),
    })
    .await
    .unwrap();
    let mut replies = FuseServiceClient::new(ch.clone())
        .fuse(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let opened = replies.message().await.unwrap().unwrap();
    assert!(
        matches!(opened.msg, Some(pb::fuse_response::Msg::Opened(_))),
        "{opened:?}"
    );
    let sensors = still.len() / 3;
    let mut detector = StillDetector::new(sensors, StillConfig::default()).unwrap();
    let mut closed = 0;
    let mut closed_by = Vec::new();
    for second in 0..seconds {
        let frames: Vec<pb::FuseFrame> = (0..100)
            .map(|i| pb::FuseFrame {
                t: (second * 100 + i) as f64 * 0.01,
                accel: still.to_vec(),
            })
            .collect();
        for f in &frames {
            let readings: Vec<_> = still
                .chunks(3)
                .map(|c| Some(nalgebra::Vector3::new(c[0], c[1], c[2])))
                .collect();
            if detector.push(f.t, &readings).unwrap().is_some() {
                closed += 1;
            }
        }
        closed_by.push(closed);
        tx.send(pb::FuseRequest {
            msg: Some(Msg::Batch(pb::FuseBatch { frames })),
        })
        .await
        .unwrap();
        let reply = replies.message().await.unwrap().unwrap();
        match reply.msg {
            Some(pb::fuse_response::Msg::Batch(b)) => {
                assert_eq!(b.frames.len(), 100);
                assert!(b.frames.iter().all(|f| f.has_estimate), "{b:?}");
            }
            other => panic!("expected a fused batch, got {other:?}"),
        }
    }
    (tx, replies, closed_by)
}

/// The readings of `session`'s first frame without a dropout: a posture
/// held still.
fn held_posture(session: &trunkcal_engine::session::Session) -> Vec<f64> {
    let i = (0..session.len())
        .find(|&i| {
            session
                .frame_readings(i)
                .iter()
                .all(|v| v.iter().all(|x| x.is_finite()))
        })
        .expect("a frame without dropouts");
    session
        .frame_readings(i)
        .iter()
        .flat_map(|v| [v.x, v.y, v.z])
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fuse_stream_killed_mid_day_keeps_its_checkpointed_evidence() {
    const CHECKPOINT_S: usize = 10;
    const SECONDS: usize = 45;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fuse-crash.db");
    let log = dir.path().join("server.log");
    let every = CHECKPOINT_S.to_string();
    let flags = ["--wear-checkpoint-seconds", every.as_str()];
    let sim = simulate(&SimConfig {
        seed: 4,
        ..SimConfig::default()
    })
    .unwrap();
    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();
    let r = calibrated_recipient(&ch, "CRASH-FUSE", &sim.mocap).await;
    assert_eq!(drift_evidence(&ch, &r.name).await, (0, 0));

    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        ..Default::default()
    };
    let (tx, replies, closed_by) =
        stream_still(&ch, open, &held_posture(&sim.mocap), SECONDS).await;
    // Killed with the stream open: nothing ends it, so only checkpoints can
    // have kept its evidence.
    server.kill();
    drop((tx, replies, ch));

    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();
    let (recordings, windows) = drift_evidence(&ch, &r.name).await;
    // A checkpoint falls due at most CHECKPOINT_S of stream time after the
    // previous one (checked at each one-second batch): everything closed
    // by then is committed; nothing the stream had not closed can be.
    let at_least = closed_by[SECONDS - CHECKPOINT_S - 2] as i64;
    let at_most = closed_by[SECONDS - 1] as i64;
    assert!(
        at_least >= 10,
        "the stream is long enough to test: {closed_by:?}"
    );
    assert_eq!(recordings, 1, "the stream is one recording");
    assert!(
        (at_least..=at_most).contains(&windows),
        "{windows} still windows survived the kill; between {at_least} and {at_most} expected"
    );
    server.kill();
    assert_intact(&db).await;
}

/// Every frame of a stored session, as read back over the API.
async fn read_frames(ch: &Channel, name: &str) -> Vec<pb::Frame> {
    let mut stream = SessionServiceClient::new(ch.clone())
        .read_session_frames(pb::ReadSessionFramesRequest {
            name: name.into(),
            chunk_frames: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut back = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        back.extend(m.frames);
    }
    back
}

/// A frame as bits (NaN payloads and signed zeros included).
fn frame_bits(f: &pb::Frame) -> (Vec<u64>, String) {
    let mut v = vec![f.t.to_bits(), u64::from(f.trial)];
    v.extend([f.ref_pitch, f.ref_roll].map(|r| r.map(f64::to_bits).unwrap_or(1)));
    v.extend(f.accel.iter().map(|a| a.to_bits()));
    (v, f.label.clone())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restore_drill_a_scheduled_backup_serves_every_acknowledged_session() {
    use pb::upload_session_request::Part;
    const SENSORS: usize = 3;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("live.db");
    let backups = dir.path().join("backups");
    let log = dir.path().join("server.log");
    let flags = [
        "--backup-dir",
        backups.to_str().unwrap(),
        "--backup-every",
        "1s",
        "--backup-keep",
        "2",
    ];
    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();
    let sensors: Vec<String> = (1..=SENSORS).map(|k| format!("s{k}")).collect();
    let r = create_recipient(&ch, "DRILL", &sensors).await;
    let mut acknowledged = Vec::new();
    for (n, frames) in [3_000usize, 7_000, 500].into_iter().enumerate() {
        let sent: Vec<pb::Frame> = (0..frames)
            .map(|i| synthetic_frame(i + n, SENSORS))
            .collect();
        let mut msgs = vec![pb::UploadSessionRequest {
            part: Some(Part::Header(pb::SessionHeader {
                parent: r.name.clone(),
                kind: pb::SessionKind::Wear as i32,
                sample_rate_hz: 100.0,
                sensors: sensors.clone(),
                notes: format!("drill {n}"),
                ..Default::default()
            })),
        }];
        msgs.extend(sent.chunks(2000).map(|c| chunk_msg(c.to_vec())));
        msgs.push(pb::UploadSessionRequest {
            part: Some(Part::End(pb::UploadEnd {
                frame_count: sent.len() as i64,
            })),
        });
        let ack = SessionServiceClient::new(ch.clone())
            .upload_session(tokio_stream::iter(msgs))
            .await
            .expect("acknowledged")
            .into_inner();
        acknowledged.push((ack, sent));
    }
    // A backup that started after the last acknowledgement (names are the
    // start time in ms) holds every acknowledged write.
    let acked_at = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis();
    let backup = wait_until(
        Duration::from_secs(30),
        "a backup after the last acknowledgement",
        async || {
            let newest = std::fs::read_dir(&backups)
                .map_err(|e| e.to_string())?
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("trunkcal-backup-") && n.ends_with(".db"))
                .max()
                .ok_or("no backup yet")?;
            let ms: u128 = newest["trunkcal-backup-".len()..newest.len() - 3]
                .parse()
                .map_err(|e| format!("{newest}: {e}"))?;
            if ms > acked_at {
                Ok(backups.join(newest))
            } else {
                Err(format!("newest is {newest}"))
            }
        },
    )
    .await;
    // Keep the backup out of the rotation's reach before the kill.
    let restored_db = dir.path().join("restored.db");
    std::fs::copy(&backup, &restored_db).unwrap();
    server.kill();
    let kept = std::fs::read_dir(&backups)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".db"))
        .count();
    assert!(kept <= 2, "--backup-keep 2 kept {kept}");
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("backup written"), "{log_text}");
    assert!(!log_text.contains("backup failed"), "{log_text}");

    // The drill: a server on the copy serves every acknowledged session,
    // its metadata and every frame bit for bit.
    let restored = Running::start(&restored_db, &log, &[]).await;
    let ch = restored.ch.clone();
    let listed = SessionServiceClient::new(ch.clone())
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions;
    let mut want: Vec<pb::Session> = acknowledged.iter().map(|(a, _)| a.clone()).collect();
    let mut got = listed.clone();
    want.sort_by(|a, b| a.name.cmp(&b.name));
    got.sort_by(|a, b| a.name.cmp(&b.name));
    assert_eq!(got, want);
    for (ack, sent) in &acknowledged {
        let back = read_frames(&ch, &ack.name).await;
        assert_eq!(back.len(), sent.len(), "{}", ack.name);
        for (i, (a, b)) in back.iter().zip(sent).enumerate() {
            assert_eq!(frame_bits(a), frame_bits(b), "{} frame {i}", ack.name);
        }
    }
    restored.kill();
    assert_intact(&restored_db).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorded_stream_killed_keeps_its_stored_chunks_as_an_interrupted_session() {
    const SECONDS: usize = 45;
    /// Frames per stored chunk (the store's `CHUNK_FRAMES`).
    const CHUNK: usize = 4096;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("record-crash.db");
    let log = dir.path().join("server.log");
    let flags = ["--wear-checkpoint-seconds", "10"];
    let sim = simulate(&SimConfig {
        seed: 5,
        ..SimConfig::default()
    })
    .unwrap();
    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();
    let r = calibrated_recipient(&ch, "CRASH-REC", &sim.mocap).await;
    let still = held_posture(&sim.mocap);
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        record: true,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let (tx, replies, _) = stream_still(&ch, open.clone(), &still, SECONDS).await;
    server.kill();
    drop((tx, replies, ch));

    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();
    let list = async |ch: &Channel| {
        SessionServiceClient::new(ch.clone())
            .list_sessions(pb::ListSessionsRequest {
                parent: r.name.clone(),
                kind: pb::SessionKind::Wear as i32,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .sessions
    };
    let wear = list(&ch).await;
    assert_eq!(wear.len(), 1, "{wear:?}");
    let kept = &wear[0];
    // 4500 frames sent: the whole chunk committed, the rest was in memory.
    assert_eq!(kept.state, pb::SessionState::Interrupted as i32, "{kept:?}");
    assert_eq!(kept.stats.as_ref().unwrap().frames, CHUNK as i64);
    let back = read_frames(&ch, &kept.name).await;
    assert_eq!(back.len(), CHUNK);
    for (i, f) in back.iter().enumerate() {
        assert_eq!(f.t.to_bits(), (i as f64 * 0.01).to_bits(), "frame {i}");
        let bits: Vec<u64> = f.accel.iter().map(|a| a.to_bits()).collect();
        let want: Vec<u64> = still.iter().map(|a| a.to_bits()).collect();
        assert_eq!(bits, want, "frame {i}");
    }
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("kept as interrupted"), "{log_text}");

    // A recording that ends normally, over several chunks, is complete
    // and whole, and its stream's checkpointed evidence is one recording.
    let (tx, mut replies, _) = stream_still(&ch, open, &still, 100).await;
    drop(tx);
    let recorded = loop {
        match replies.message().await.unwrap().and_then(|m| m.msg) {
            Some(pb::fuse_response::Msg::RecordedSession(name)) => break name,
            Some(_) => continue,
            None => panic!("the stream ended without naming its recording"),
        }
    };
    let wear = list(&ch).await;
    let done = wear.iter().find(|s| s.name == recorded).expect("listed");
    assert_eq!(done.state, pb::SessionState::Complete as i32, "{done:?}");
    assert_eq!(done.stats.as_ref().unwrap().frames, 10_000);
    let back = read_frames(&ch, &recorded).await;
    assert_eq!(back.len(), 10_000);
    assert!(
        back.iter()
            .enumerate()
            .all(|(i, f)| f.t.to_bits() == (i as f64 * 0.01).to_bits())
    );
    let (recordings, _) = drift_evidence(&ch, &r.name).await;
    assert_eq!(recordings, 2, "the interrupted stream's and this one's");
    server.kill();
    assert_intact(&db).await;
}

/// Pages the database at `db` holds now (WAL included), read apart from
/// the server.
async fn page_count(db: &Path) -> u64 {
    pragma(db, "PRAGMA page_count").await
}

/// What `statement`, an integer PRAGMA, says of the database at `db`, read
/// apart from the server.
async fn pragma(db: &Path, statement: &'static str) -> u64 {
    use sqlx::{ConnectOptions, Connection};
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .connect()
        .await
        .unwrap();
    let n: i64 = sqlx::query_scalar(statement)
        .fetch_one(&mut conn)
        .await
        .unwrap();
    conn.close().await.unwrap();
    n as u64
}

/// Uploads `frames` synthetic frames of `sensors` sensors as a wear session.
async fn upload_wear(
    ch: &Channel,
    parent: &str,
    sensors: &[String],
    frames: usize,
    notes: &str,
) -> Result<(pb::Session, Vec<pb::Frame>), tonic::Status> {
    use pb::upload_session_request::Part;
    let sent: Vec<pb::Frame> = (0..frames)
        .map(|i| synthetic_frame(i, sensors.len()))
        .collect();
    let mut msgs = vec![pb::UploadSessionRequest {
        part: Some(Part::Header(pb::SessionHeader {
            parent: parent.into(),
            kind: pb::SessionKind::Wear as i32,
            sample_rate_hz: 100.0,
            sensors: sensors.to_vec(),
            notes: notes.into(),
            ..Default::default()
        })),
    }];
    msgs.extend(sent.chunks(2000).map(|c| chunk_msg(c.to_vec())));
    msgs.push(pb::UploadSessionRequest {
        part: Some(Part::End(pb::UploadEnd {
            frame_count: sent.len() as i64,
        })),
    });
    let ack = SessionServiceClient::new(ch.clone())
        .upload_session(tokio_stream::iter(msgs))
        .await?
        .into_inner();
    Ok((ack, sent))
}

async fn wear_sessions(ch: &Channel, parent: &str) -> Vec<pb::Session> {
    SessionServiceClient::new(ch.clone())
        .list_sessions(pb::ListSessionsRequest {
            parent: parent.into(),
            page_size: 1000,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_database_refuses_writes_whole_keeps_serving_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("full.db");
    let log = dir.path().join("server.log");
    let sim = simulate(&SimConfig {
        seed: 6,
        ..SimConfig::default()
    })
    .unwrap();
    // A calibrated recipient first, with room; then the same database
    // allowed only about 1 MiB more than it holds.
    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let calibrated = calibrated_recipient(&ch, "FULL-FUSE", &sim.mocap).await;
    let sensors = vec!["a".to_string(), "b".to_string()];
    let r = create_recipient(&ch, "FULL-UP", &sensors).await;
    server.kill();
    drop(ch);
    let cap = (page_count(&db).await + 256) * 4096;
    let cap = cap.to_string();
    let flags = ["--max-db-bytes", cap.as_str()];
    let server = Running::start(&db, &log, &flags).await;
    let ch = server.ch.clone();

    // Uploads of ~0.4 MB each until the database is full.
    let mut acknowledged = Vec::new();
    let refused = loop {
        assert!(acknowledged.len() < 10, "never full: {cap} bytes");
        match upload_wear(&ch, &r.name, &sensors, 5000, "fill").await {
            Ok(done) => acknowledged.push(done),
            Err(status) => break status,
        }
    };
    assert_eq!(
        refused.code(),
        tonic::Code::ResourceExhausted,
        "{refused:?}"
    );
    assert!(refused.message().contains("storage is full"), "{refused:?}");
    assert!(!acknowledged.is_empty(), "room for one upload at least");
    // Nothing half-written: exactly the acknowledged sessions, whole.
    let listed = wear_sessions(&ch, &r.name).await;
    assert_eq!(listed.len(), acknowledged.len(), "{listed:?}");
    let (first, sent) = &acknowledged[0];
    let back = read_frames(&ch, &first.name).await;
    assert_eq!(back.len(), sent.len());
    assert!(
        back.iter()
            .zip(sent)
            .all(|(a, b)| frame_bits(a) == frame_bits(b))
    );
    // Fuse goes on (its evidence checkpoints fail and are logged).
    let open = pb::FuseOpen {
        recipient: calibrated.name.clone(),
        ..Default::default()
    };
    let (tx, replies, _) = stream_still(&ch, open, &held_posture(&sim.mocap), 3).await;
    drop((tx, replies));

    // Space returns (the filler sessions deleted): writes pass again, with
    // no restart.
    RecipientServiceClient::new(ch.clone())
        .delete_recipient(pb::DeleteRecipientRequest {
            name: r.name.clone(),
        })
        .await
        .expect("a delete frees space, it needs none");
    let r2 = create_recipient(&ch, "FULL-AGAIN", &sensors).await;
    let (again, _) = upload_wear(&ch, &r2.name, &sensors, 5000, "after")
        .await
        .expect("the server recovers by itself once space is freed");
    assert_eq!(wear_sessions(&ch, &r2.name).await, vec![again]);
    server.kill();
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("database full"), "{log_text}");
    assert_intact(&db).await;
}

/// Uploads wear to `parent` until the database refuses one, each size of
/// `sizes` in turn (frames, largest first), so that at the end too little
/// is left for even the smallest. Returns how many were acknowledged.
async fn fill_database(ch: &Channel, parent: &str, sensors: &[String], sizes: &[usize]) -> usize {
    let mut acknowledged = 0;
    for &frames in sizes {
        loop {
            assert!(acknowledged < 200, "never full");
            match upload_wear(ch, parent, sensors, frames, "fill").await {
                Ok(_) => acknowledged += 1,
                Err(status) => {
                    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
                    assert!(status.message().contains("storage is full"), "{status:?}");
                    break;
                }
            }
        }
    }
    acknowledged
}

async fn versions(ch: &Channel, recipient: &str) -> Vec<pb::Calibration> {
    CalibrationServiceClient::new(ch.clone())
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: recipient.into(),
            page_size: 100,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .calibrations
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_database_interrupts_a_recording_at_once_and_refuses_a_fit_whole() {
    const CHUNK: i64 = 4096;
    let FullDiskWorld {
        _dir,
        db,
        log,
        sim,
        server,
        r,
        training,
        sensors,
        filler,
    } = FullDiskWorld::start(7, "FULL-JOB", "FULL-FILLER").await;
    server.kill();
    let fit = |request_id: &str| pb::StartCalibrationRequest {
        parent: r.name.clone(),
        spec: Some(pb::CalibrationSpec {
            training_session: training.name.clone(),
            training_trials: "0-1".into(),
            method: pb::CalibrationMethod::Mocap as i32,
            ..Default::default()
        }),
        request_id: request_id.into(),
    };

    // About 1 MiB more than the database holds; a lapsed lease requeues a
    // job within 2 s.
    let cap = ((page_count(&db).await + 256) * 4096).to_string();
    let full = ["--max-db-bytes", cap.as_str(), "--job-lease-seconds", "2"];
    let server = Running::start(&db, &log, &full).await;
    let ch = server.ch.clone();
    let before = versions(&ch, &r.name).await;
    let queued = CalibrationServiceClient::new(ch.clone())
        .start_calibration(fit("6a1f0c2e-full-disk-job-0000"))
        .await
        .unwrap()
        .into_inner();
    // A recording under way stores its first chunk while there is room.
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        record: true,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    let still = held_posture(&sim.mocap);
    let (tx, mut replies, _) = stream_still(&ch, open, &still, 45).await;
    let recording = wear_sessions(&ch, &r.name)
        .await
        .into_iter()
        .find(|s| s.kind == pb::SessionKind::Wear as i32)
        .expect("the recording's session exists from its first chunk");
    assert_eq!(recording.state, pb::SessionState::Recording as i32);

    // Then the disk fills up.
    let filled = fill_database(&ch, &filler.name, &sensors, &[5000, 500, 50, 5]).await;
    assert!(filled > 0, "there was room for one upload at least");

    // StartCalibration meets the full disk: a job's row is small and may
    // still fit where a session did not, so fits are queued until one is
    // refused, whole, naming the cause; none of them half-made.
    let mut accepted = vec![queued.name.clone()];
    let refused = loop {
        assert!(accepted.len() < 50, "never full");
        let id = format!("6a1f0c2e-full-disk-job-{:04}", accepted.len() + 1);
        match CalibrationServiceClient::new(ch.clone())
            .start_calibration(fit(&id))
            .await
        {
            Ok(j) => accepted.push(j.into_inner().name),
            Err(status) => break status,
        }
    };
    assert_eq!(
        refused.code(),
        tonic::Code::ResourceExhausted,
        "{refused:?}"
    );
    assert!(refused.message().contains("storage is full"), "{refused:?}");
    let jobs = JobServiceClient::new(ch.clone())
        .list_jobs(pb::ListJobsRequest {
            parent: r.name.clone(),
            page_size: 100,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    // The first recipient's fit, and the accepted ones.
    assert_eq!(jobs.len(), accepted.len() + 1, "{jobs:?}");

    // The recording's next chunk cannot be stored: the stream ends with
    // RESOURCE_EXHAUSTED and the session reads `interrupted` now, with its
    // first chunk, not `recording` until some restart.
    let frames: Vec<pb::FuseFrame> = (4500..8700)
        .map(|i| pb::FuseFrame {
            t: i as f64 * 0.01,
            accel: still.clone(),
        })
        .collect();
    tx.send(pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Batch(pb::FuseBatch { frames })),
    })
    .await
    .unwrap();
    let ended = loop {
        match replies.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the stream ended without an error"),
            Err(status) => break status,
        }
    };
    assert_eq!(ended.code(), tonic::Code::ResourceExhausted, "{ended:?}");
    let now = SessionServiceClient::new(ch.clone())
        .get_session(pb::GetSessionRequest {
            name: recording.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(now.state, pb::SessionState::Interrupted as i32, "{now:?}");
    assert_eq!(now.stats.unwrap().frames, CHUNK);
    assert_eq!(
        read_frames(&ch, &recording.name).await.len(),
        CHUNK as usize
    );
    drop((tx, replies));

    // A fit accepted while its row fitted either stored its version before
    // the disk filled or could not, and is tried again (each lapsed lease):
    // which depends on timing, so only the end is checked, once space
    // returns, and that no version was half-written.
    // Space returns: every accepted fit finishes, each exactly once, with
    // no restart.
    RecipientServiceClient::new(ch.clone())
        .delete_recipient(pb::DeleteRecipientRequest {
            name: filler.name.clone(),
        })
        .await
        .unwrap();
    for name in &accepted {
        let done = wait_until(Duration::from_secs(120), "the fit finishes", async || {
            let j = job(&ch, name).await;
            if j.done { Ok(j) } else { Err(format!("{j:?}")) }
        })
        .await;
        assert_eq!(done.state, pb::JobState::Succeeded as i32, "{done:?}");
    }
    let after = versions(&ch, &r.name).await;
    assert_eq!(after.len(), before.len() + accepted.len(), "{after:?}");
    server.kill();
    assert_intact(&db).await;
}

/// The next message of a WatchJob stream (which ends only once the job is
/// done).
async fn next_update(watch: &mut tonic::Streaming<pb::Job>) -> pb::Job {
    watch
        .message()
        .await
        .expect("the watch goes on")
        .expect("a watch ends only after the job is done")
}

/// Issue 14: a fit whose version cannot be stored (the storage full) keeps
/// the version and says why through WatchJob, GetJob and ListJobs; once
/// space is freed through the API the version is stored exactly once, with
/// no refit and no restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_that_cannot_store_its_version_says_why_and_stores_it_once_space_returns() {
    // Pages left for the job's row, its claim and its progress reports:
    // fewer than a version's document alone takes (checked below).
    const SPARE_PAGES: u64 = 3;
    let FullDiskWorld {
        _dir,
        db,
        log,
        server,
        r,
        training,
        sensors,
        filler,
        ..
    } = FullDiskWorld::start(8, "WAIT-STORE", "WAIT-FILLER").await;
    for _ in 0..2 {
        upload_wear(&server.ch, &filler.name, &sensors, 5000, "room to free")
            .await
            .unwrap();
    }
    let before = versions(&server.ch, &r.name).await;
    let document = before[0].document_json.len() as u64;
    assert!(
        document > (SPARE_PAGES + 1) * 4096,
        "a version ({document} bytes) must not fit in {SPARE_PAGES} pages"
    );
    server.kill();

    // Free pages inside the file are room too.
    let free = pragma(&db, "PRAGMA freelist_count").await;
    assert!(free < SPARE_PAGES, "{free} free pages");
    let cap = ((page_count(&db).await + SPARE_PAGES - free) * 4096).to_string();
    let server = Running::start(&db, &log, &["--max-db-bytes", cap.as_str()]).await;
    let ch = server.ch.clone();
    let started = CalibrationServiceClient::new(ch.clone())
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: training.name.clone(),
                training_trials: "0-1".into(),
                method: pb::CalibrationMethod::Mocap as i32,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .expect("a job's row fits in the spare pages")
        .into_inner();
    let mut watch = JobServiceClient::new(ch.clone())
        .watch_job(pb::WatchJobRequest {
            name: started.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    let waiting = loop {
        let j = next_update(&mut watch).await;
        assert!(!j.done, "the job ended instead of waiting: {j:?}");
        if !j.wait_reason.is_empty() {
            break j;
        }
    };
    assert_eq!(waiting.state, pb::JobState::Running as i32, "{waiting:?}");
    for needle in ["storage is full", "--max-db-bytes", "RESOURCE_EXHAUSTED"] {
        assert!(waiting.wait_reason.contains(needle), "{waiting:?}");
    }
    assert_eq!(
        job(&ch, &started.name).await.wait_reason,
        waiting.wait_reason
    );
    let listed = JobServiceClient::new(ch.clone())
        .list_jobs(pb::ListJobsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    let listed = listed.iter().find(|j| j.name == started.name).unwrap();
    assert_eq!(listed.wait_reason, waiting.wait_reason);
    assert_eq!(versions(&ch, &r.name).await, before, "nothing half-written");

    // Space returns: the kept version is stored, once, by the same attempt.
    RecipientServiceClient::new(ch.clone())
        .delete_recipient(pb::DeleteRecipientRequest {
            name: filler.name.clone(),
        })
        .await
        .expect("a delete frees space, it needs none");
    let done = loop {
        let j = next_update(&mut watch).await;
        if j.done {
            break j;
        }
    };
    assert_eq!(done.state, pb::JobState::Succeeded as i32, "{done:?}");
    assert_eq!(
        (done.attempts, done.wait_reason.as_str()),
        (1, ""),
        "{done:?}"
    );
    let after = versions(&ch, &r.name).await;
    assert_eq!(after.len(), before.len() + 1, "{after:?}");
    assert!(
        after.iter().any(|c| c.name == done.calibration),
        "{after:?}"
    );
    server.kill();
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("cannot be stored yet"), "{log_text}");
    assert_intact(&db).await;
}

/// `recipient`'s first motion-capture session.
/// What the full-disk tests start from: a server on a fresh file, a
/// calibrated recipient with its motion-capture session, and a second
/// recipient whose uploads fill the database and are deleted to free it.
struct FullDiskWorld {
    _dir: tempfile::TempDir,
    db: PathBuf,
    log: PathBuf,
    sim: SimulatedRecipient,
    server: Running,
    r: pb::Recipient,
    training: pb::Session,
    sensors: Vec<String>,
    filler: pb::Recipient,
}

impl FullDiskWorld {
    async fn start(seed: u64, code: &str, filler_code: &str) -> FullDiskWorld {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join(format!("{}.db", code.to_lowercase()));
        let log = dir.path().join("server.log");
        let sim = simulate(&SimConfig {
            seed,
            ..SimConfig::default()
        })
        .unwrap();
        let server = Running::start(&db, &log, &[]).await;
        let r = calibrated_recipient(&server.ch, code, &sim.mocap).await;
        let training = mocap_session(&server.ch, &r.name).await;
        let sensors = vec!["a".to_string(), "b".to_string()];
        let filler = create_recipient(&server.ch, filler_code, &sensors).await;
        FullDiskWorld {
            _dir: dir,
            db,
            log,
            sim,
            server,
            r,
            training,
            sensors,
            filler,
        }
    }
}

async fn mocap_session(ch: &Channel, recipient: &str) -> pb::Session {
    SessionServiceClient::new(ch.clone())
        .list_sessions(pb::ListSessionsRequest {
            parent: recipient.into(),
            kind: pb::SessionKind::Mocap as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions
        .remove(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupted_chunk_is_data_loss_for_its_session_only() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("corrupt.db");
    let log = dir.path().join("server.log");
    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let sensors = vec!["a".to_string(), "b".to_string(), "c".to_string()];
    let r = create_recipient(&ch, "CORRUPT", &sensors).await;
    let (bad, _) = upload_wear(&ch, &r.name, &sensors, 9000, "bad")
        .await
        .unwrap();
    let (good, sent) = upload_wear(&ch, &r.name, &sensors, 3000, "good")
        .await
        .unwrap();
    server.kill();
    drop(ch);

    // One bit of the bad session's second chunk flips on disk.
    let bad_id = bad.name.rsplit('/').next().unwrap().to_string();
    {
        use sqlx::{ConnectOptions, Connection};
        let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&db)
            .connect()
            .await
            .unwrap();
        let mut bytes: Vec<u8> =
            sqlx::query_scalar("SELECT bytes FROM session_chunks WHERE session_id = ? AND seq = 1")
                .bind(&bad_id)
                .fetch_one(&mut conn)
                .await
                .unwrap();
        bytes[100] ^= 1;
        let n = sqlx::query("UPDATE session_chunks SET bytes = ? WHERE session_id = ? AND seq = 1")
            .bind(&bytes)
            .bind(&bad_id)
            .execute(&mut conn)
            .await
            .unwrap()
            .rows_affected();
        assert_eq!(n, 1);
        conn.close().await.unwrap();
    }

    let server = Running::start(&db, &log, &[]).await;
    let ch = server.ch.clone();
    let mut stream = SessionServiceClient::new(ch.clone())
        .read_session_frames(pb::ReadSessionFramesRequest {
            name: bad.name.clone(),
            chunk_frames: 0,
        })
        .await;
    let status = loop {
        match &mut stream {
            Err(s) => break s.clone(),
            Ok(s) => match s.get_mut().message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the corrupted session was read without an error"),
                Err(e) => break e,
            },
        }
    };
    assert_eq!(status.code(), tonic::Code::DataLoss, "{status:?}");
    assert!(
        status.message().contains(&bad_id) && status.message().contains("chunk 1"),
        "{status:?}"
    );
    // Only that session: the other reads back whole, listings work.
    let back = read_frames(&ch, &good.name).await;
    assert_eq!(back.len(), sent.len());
    assert!(
        back.iter()
            .zip(&sent)
            .all(|(a, b)| frame_bits(a) == frame_bits(b))
    );
    assert_eq!(wear_sessions(&ch, &r.name).await.len(), 2);
    server.kill();
}

/// The server started on `db` and what it said on stderr, once it exits.
fn start_refused(db: &Path) -> (std::process::ExitStatus, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_trunkcal-server"))
        .args(["--db", db.to_str().unwrap()])
        .args(["--listen", "127.0.0.1:0", "--insecure-local"])
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    (
        out.status,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_not_a_database_or_locked_at_start_is_a_clear_error() {
    use sqlx::{ConnectOptions, Connection};
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.db");
    std::fs::write(&junk, vec![0x5a; 8192]).unwrap();
    let (status, stderr) = start_refused(&junk);
    assert!(!status.success());
    assert!(
        stderr.contains("junk.db cannot be opened") && stderr.contains("not a database"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    // A path SQLite cannot open as a file at all (a directory: what this
    // test, run as root, can make unreadable; file modes do not stop root).
    let not_a_file = dir.path().join("a-directory.db");
    std::fs::create_dir(&not_a_file).unwrap();
    let (status, stderr) = start_refused(&not_a_file);
    assert!(!status.success());
    assert!(
        stderr.contains("a-directory.db cannot be opened")
            && stderr.contains("readable and writable by this user"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    // Another process holds the file's exclusive lock.
    let db = dir.path().join("held.db");
    drop(Store::open(&db).await.unwrap());
    let mut holder = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(&db)
        .pragma("locking_mode", "EXCLUSIVE")
        .connect()
        .await
        .unwrap();
    sqlx::query("BEGIN EXCLUSIVE")
        .execute(&mut holder)
        .await
        .unwrap();
    let (status, stderr) = tokio::task::spawn_blocking(move || start_refused(&db))
        .await
        .unwrap();
    assert!(!status.success());
    assert!(
        stderr.contains("held.db is locked by another process"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    holder.close().await.unwrap();
}

/// The version a Fuse stream for `recipient` opens on (the active one).
async fn opened_version(ch: &Channel, recipient: &str) -> i64 {
    use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(pb::FuseRequest {
        msg: Some(pb::fuse_request::Msg::Open(pb::FuseOpen {
            recipient: recipient.into(),
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    let mut replies = FuseServiceClient::new(ch.clone())
        .fuse(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("the stream opens")
        .into_inner();
    let first = replies.message().await.unwrap().expect("an opening reply");
    match first.msg {
        Some(pb::fuse_response::Msg::Opened(o)) => o.version,
        other => panic!("expected the opening, got {other:?}"),
    }
}

/// A new Fuse stream on `ch` for `recipient`, fed `frames` frames of
/// `session` in one batch: the version it opened on and the fused frames.
async fn fuse_through(
    ch: &Channel,
    recipient: &str,
    session: &trunkcal_engine::session::Session,
    frames: usize,
) -> (i64, Vec<pb::FusedFrame>) {
    use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
    use trunkcal_proto::wire::flat_readings;
    let batch = (0..frames)
        .map(|i| pb::FuseFrame {
            t: session.t(i),
            accel: flat_readings(session.frame_readings(i)),
        })
        .collect();
    let msgs = [
        pb::fuse_request::Msg::Open(pb::FuseOpen {
            recipient: recipient.into(),
            sample_rate_hz: 100.0,
            ..Default::default()
        }),
        pb::fuse_request::Msg::Batch(pb::FuseBatch { frames: batch }),
    ]
    .map(|m| pb::FuseRequest { msg: Some(m) });
    let mut replies = FuseServiceClient::new(ch.clone())
        .fuse(tokio_stream::iter(msgs))
        .await
        .expect("the stream opens")
        .into_inner();
    let (mut version, mut fused) = (None, Vec::new());
    while let Some(m) = replies.message().await.expect("the stream ends cleanly") {
        match m.msg {
            Some(pb::fuse_response::Msg::Opened(o)) => version = Some(o.version),
            Some(pb::fuse_response::Msg::Batch(b)) => fused.extend(b.frames),
            other => panic!("unexpected reply {other:?}"),
        }
    }
    (version.expect("an opening reply"), fused)
}

/// Issue 15: three replicas on one PostgreSQL database. An upload through
/// one is calibrated through the other; the replica that runs the fit is
/// SIGKILLed mid-way and the other finishes it exactly once after the
/// lease lapses; an activation through the survivor is what a new Fuse
/// stream on a third replica fuses with, although that one had cached the
/// previous version.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_on_postgres_share_work_and_a_killed_fit_finishes_once() {
    let url = trunkcal_testpg::database().await;
    let dir = tempfile::tempdir().unwrap();
    let logs = [dir.path().join("a.log"), dir.path().join("b.log")];
    let lease = ["--job-lease-seconds", "2"];
    let ports = [free_port(), free_port()];
    let mut servers = [
        Some(spawn_on(&url, ports[0], &logs[0], &lease)),
        Some(spawn_on(&url, ports[1], &logs[1], &lease)),
    ];
    let chans = [connect(ports[0]).await, connect(ports[1]).await];
    let sim = simulate(&SimConfig {
        seed: 15,
        ..SimConfig::default()
    })
    .unwrap();

    // A first version through replica 0, uploaded and calibrated there.
    let r = calibrated_recipient(&chans[0], "REPLICA-1", &sim.mocap).await;
    assert_eq!(opened_version(&chans[1], &r.name).await, 1);
    let session = SessionServiceClient::new(chans[1].clone())
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .expect("replica 1 lists what replica 0 stored")
        .into_inner()
        .sessions
        .remove(0);

    // A slow fit started through replica 1 on the session uploaded through 0.
    let started = CalibrationServiceClient::new(chans[1].clone())
        .start_calibration(pb::StartCalibrationRequest {
            parent: r.name.clone(),
            spec: Some(pb::CalibrationSpec {
                training_session: session.name.clone(),
                training_trials: "0-1".into(),
                method: pb::CalibrationMethod::Mocap as i32,
                solver: pb::Solver::Paper as i32,
                starts: 40,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    wait_until(
        Duration::from_secs(60),
        "the fit is under way",
        async || {
            let j = job(&chans[0], &started.name).await;
            let fitting = matches!(j.stage.as_str(), "rotations" | "fusion");
            if j.state == pb::JobState::Running as i32 && fitting {
                Ok(())
            } else {
                Err(format!("{j:?}"))
            }
        },
    )
    .await;
    // The replica whose worker claimed it says so in its log.
    let id = started.name.strip_prefix("jobs/").unwrap();
    let runs: Vec<usize> = (0..2)
        .filter(|&k| {
            std::fs::read_to_string(&logs[k])
                .unwrap()
                .lines()
                .any(|l| l.contains(id) && l.contains("claimed"))
        })
        .collect();
    assert_eq!(runs.len(), 1, "exactly one replica claimed the job");
    let (killed, survivor) = (runs[0], 1 - runs[0]);
    let mut victim = servers[killed].take().unwrap();
    victim.kill().expect("SIGKILL");
    victim.wait().unwrap();

    let finished = wait_until(
        Duration::from_secs(300),
        "the surviving replica finishes the job",
        async || {
            let j = job(&chans[survivor], &started.name).await;
            if j.done { Ok(j) } else { Err(format!("{j:?}")) }
        },
    )
    .await;
    assert_eq!(
        finished.state,
        pb::JobState::Succeeded as i32,
        "{finished:?}"
    );
    assert_eq!(
        finished.attempts, 2,
        "claimed before the kill and once after"
    );
    let versions = CalibrationServiceClient::new(chans[survivor].clone())
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .calibrations;
    assert_eq!(versions.len(), 2, "the killed fit made exactly one version");
    assert_eq!(versions[0].job, started.name);

    // A third replica joins; its first stream opens on version 1, which it
    // caches. The survivor activates version 2, and the third replica's next
    // stream fuses on it: uploaded through one replica, calibrated through
    // another, fused through a third, whose cache did not hide the change.
    let third = free_port();
    let log_c = dir.path().join("c.log");
    let mut c = spawn_on(&url, third, &log_c, &lease);
    let ch_c = connect(third).await;
    assert_eq!(opened_version(&ch_c, &r.name).await, 1);
    CalibrationServiceClient::new(chans[survivor].clone())
        .activate_calibration(pb::ActivateCalibrationRequest {
            name: finished.calibration.clone(),
            actor: "replica test".into(),
            ..Default::default()
        })
        .await
        .unwrap();
    let (version, fused) = fuse_through(&ch_c, &r.name, &sim.mocap, 50).await;
    assert_eq!(version, 2, "an activation on another replica is seen");
    assert_eq!(fused.len(), 50);
    assert!(fused.iter().all(|f| f.has_estimate), "{fused:?}");
    c.kill().unwrap();
    c.wait().unwrap();
    let mut rest = servers[survivor].take().unwrap();
    rest.kill().unwrap();
    rest.wait().unwrap();
}

/// Issue 15: a replica SIGKILLed while a Fuse stream records through it
/// leaves the recording to the others: once its lease lapses, another
/// replica marks it `interrupted`, keeping its committed chunk. A recording
/// streamed through that other replica, made before the kill, stays
/// `recording` meanwhile (its stream's heartbeat renews it) and completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_replicas_recording_is_interrupted_by_another_once_its_lease_lapses() {
    /// Frames per stored chunk (the store's `CHUNK_FRAMES`).
    const CHUNK: usize = 4096;
    const SECONDS: usize = 45;
    let url = trunkcal_testpg::database().await;
    let dir = tempfile::tempdir().unwrap();
    let flags = ["--recording-lease-seconds", "2"];
    let ports = [free_port(), free_port()];
    let mut a = spawn_on(&url, ports[0], &dir.path().join("a.log"), &flags);
    let mut b = spawn_on(&url, ports[1], &dir.path().join("b.log"), &flags);
    let chans = [connect(ports[0]).await, connect(ports[1]).await];
    let sim = simulate(&SimConfig {
        seed: 16,
        ..SimConfig::default()
    })
    .unwrap();
    let r = calibrated_recipient(&chans[0], "LEASE-1", &sim.mocap).await;
    let still = held_posture(&sim.mocap);
    let open = pb::FuseOpen {
        recipient: r.name.clone(),
        record: true,
        sample_rate_hz: 100.0,
        ..Default::default()
    };
    // 4 500 frames each: a whole chunk committed, the rest in memory.
    let (tx_a, replies_a, _) = stream_still(&chans[0], open.clone(), &still, SECONDS).await;
    let (tx_b, mut replies_b, _) = stream_still(&chans[1], open, &still, SECONDS).await;
    a.kill().expect("SIGKILL");
    a.wait().unwrap();
    drop((tx_a, replies_a));

    let wear = async || {
        let all = wear_sessions(&chans[1], &r.name).await;
        let wear = pb::SessionKind::Wear as i32;
        all.into_iter()
            .filter(|s| s.kind == wear)
            .collect::<Vec<_>>()
    };
    let state = |s: &pb::Session| pb::SessionState::try_from(s.state).unwrap();
    let seen = wait_until(
        Duration::from_secs(60),
        "the surviving replica marks the dead one's recording interrupted",
        async || {
            let sessions = wear().await;
            if sessions
                .iter()
                .any(|s| state(s) == pb::SessionState::Interrupted)
            {
                Ok(sessions)
            } else {
                Err(format!("{sessions:?}"))
            }
        },
    )
    .await;
    // By now the live recording's first lease has lapsed too (it was made
    // before the kill): only its heartbeat kept it `recording`.
    let mut states: Vec<_> = seen
        .iter()
        .map(|s| (state(s), s.stats.unwrap().frames))
        .collect();
    states.sort_by_key(|(s, _)| *s as i32);
    assert_eq!(
        states,
        [
            (pb::SessionState::Recording, CHUNK as i64),
            (pb::SessionState::Interrupted, CHUNK as i64),
        ],
        "{seen:?}"
    );
    let kept = seen
        .iter()
        .find(|s| state(s) == pb::SessionState::Interrupted)
        .unwrap();
    assert_eq!(read_frames(&chans[1], &kept.name).await.len(), CHUNK);

    drop(tx_b);
    let recorded = loop {
        match replies_b.message().await.unwrap().and_then(|m| m.msg) {
            Some(pb::fuse_response::Msg::RecordedSession(name)) => break name,
            Some(_) => continue,
            None => panic!("the stream ended without naming its recording"),
        }
    };
    let done = wear().await;
    let done = done.iter().find(|s| s.name == recorded).expect("listed");
    assert_eq!(state(done), pb::SessionState::Complete, "{done:?}");
    assert_eq!(done.stats.unwrap().frames, (SECONDS * 100) as i64);
    b.kill().unwrap();
    b.wait().unwrap();
}
