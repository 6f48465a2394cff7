//! Helpers several areas share: a simulated recipient, a mocap fit, reading
//! frames back, running a Fuse stream to its end, status checks.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use trunkcal_e2e::{
    Clients, frames_pb, fuse_batch, fuse_open, req, same_bits, upload_messages, wait_until,
};
use trunkcal_engine::fusion::FusionKind;
use trunkcal_engine::session::Session;
use trunkcal_engine::simulate::{SimConfig, SimulatedRecipient, simulate};
use trunkcal_proto::v1 as pb;

pub(crate) fn recipient_sim(seed: u64) -> SimulatedRecipient {
    simulate(&SimConfig {
        seed,
        ..SimConfig::default()
    })
    .expect("simulation is valid")
}

pub(crate) fn mocap_spec(session: &str) -> pb::CalibrationSpec {
    pb::CalibrationSpec {
        training_session: session.into(),
        training_trials: "0-4".into(),
        test_session: session.into(),
        test_trials: "5-9".into(),
        method: pb::CalibrationMethod::Mocap as i32,
        solver: pb::Solver::Exact as i32,
        ..Default::default()
    }
}

/// Every job of `recipient` (one page holds them all here).
pub(crate) async fn list_jobs(c: &mut Clients, recipient: &str) -> Vec<pb::Job> {
    c.jobs
        .list_jobs(pb::ListJobsRequest {
            parent: recipient.into(),
            ..Default::default()
        })
        .await
        .expect("jobs listed")
        .into_inner()
        .jobs
}

/// Every version of `recipient`, newest first (one page holds them all here).
pub(crate) async fn list_calibrations(c: &mut Clients, recipient: &str) -> Vec<pb::Calibration> {
    c.calibrations
        .list_calibrations(pb::ListCalibrationsRequest {
            parent: recipient.into(),
            ..Default::default()
        })
        .await
        .expect("calibrations listed")
        .into_inner()
        .calibrations
}

pub(crate) async fn read_frames(c: &mut Clients, session: &str) -> Vec<pb::Frame> {
    let mut stream = c
        .sessions
        .read_session_frames(pb::ReadSessionFramesRequest {
            name: session.into(),
            chunk_frames: 777,
        })
        .await
        .expect("read starts")
        .into_inner();
    let mut out = Vec::new();
    while let Some(m) = stream.message().await.expect("read stream healthy") {
        out.extend(m.frames);
    }
    out
}

/// The stored frames of `name` are `session`'s, bit for bit.
pub(crate) async fn assert_frames_stored(c: &mut Clients, name: &str, session: &Session) {
    assert_frames_identical(&read_frames(c, name).await, &frames_pb(session));
}

fn assert_frames_identical(a: &[pb::Frame], b: &[pb::Frame]) {
    assert_eq!(a.len(), b.len(), "frame count");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let opt_bits = |v: Option<f64>| v.map(f64::to_bits);
        assert!(same_bits(x.t, y.t), "frame {i} t");
        assert_eq!(x.trial, y.trial, "frame {i} trial");
        assert_eq!(x.label, y.label, "frame {i} label");
        assert_eq!(
            opt_bits(x.ref_pitch),
            opt_bits(y.ref_pitch),
            "frame {i} ref_pitch"
        );
        assert_eq!(
            opt_bits(x.ref_roll),
            opt_bits(y.ref_roll),
            "frame {i} ref_roll"
        );
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.accel), bits(&y.accel), "frame {i} accel");
    }
}

pub(crate) fn fuse_requests(
    open: pb::FuseOpen,
    frames: Vec<pb::FuseFrame>,
    batch: usize,
) -> Vec<pb::FuseRequest> {
    let mut msgs = vec![fuse_open(open)];
    msgs.extend(frames.chunks(batch).map(|b| fuse_batch(b.to_vec())));
    msgs
}

/// Everything a Fuse stream sent: the opening, the fused frames in order,
/// the recorded session if any, and the closing status.
#[derive(Debug, Default)]
pub(crate) struct FuseOutcome {
    pub(crate) opened: Option<pb::FuseOpened>,
    pub(crate) frames: Vec<pb::FusedFrame>,
    pub(crate) recorded: Option<String>,
    pub(crate) end: Option<tonic::Status>,
}

pub(crate) async fn run_fuse(
    c: &mut Clients,
    msgs: Vec<pb::FuseRequest>,
) -> Result<FuseOutcome, tonic::Status> {
    run_fuse_as(c, msgs, None).await
}

/// [`run_fuse`] as the caller `token`.
pub(crate) async fn run_fuse_as(
    c: &mut Clients,
    msgs: Vec<pb::FuseRequest>,
    token: Option<&str>,
) -> Result<FuseOutcome, tonic::Status> {
    use pb::fuse_response::Msg;
    let mut stream = c
        .fuse
        .fuse(req(tokio_stream::iter(msgs), token))
        .await?
        .into_inner();
    let mut out = FuseOutcome::default();
    loop {
        match stream.message().await {
            Ok(Some(m)) => match m.msg {
                Some(Msg::Opened(o)) => out.opened = Some(o),
                Some(Msg::Batch(b)) => out.frames.extend(b.frames),
                Some(Msg::RecordedSession(s)) => out.recorded = Some(s),
                None => panic!("empty response"),
            },
            Ok(None) => break,
            Err(s) => {
                out.end = Some(s);
                break;
            }
        }
    }
    Ok(out)
}

pub(crate) fn metric(m: &pb::Metrics, fusion: pb::Fusion) -> (f64, f64) {
    let f = m
        .fusions
        .iter()
        .find(|f| f.fusion == fusion as i32)
        .unwrap_or_else(|| panic!("{fusion:?} metrics present"));
    let a = f.metrics.as_ref().expect("axis metrics");
    (
        a.pitch.as_ref().expect("pitch").rmse_deg,
        a.roll.as_ref().expect("roll").rmse_deg,
    )
}

pub(crate) fn kind_pb(k: FusionKind) -> pb::Fusion {
    match k {
        FusionKind::Weighted => pb::Fusion::Weighted,
        FusionKind::Townsend => pb::Fusion::Townsend,
        FusionKind::Gain => pb::Fusion::Gain,
    }
}

pub(crate) fn assert_invalid(status: &tonic::Status, field: &str) {
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains(field),
        "message {:?} should name {field}",
        status.message()
    );
}

/// The code of a call's outcome (`Ok` for a success).
pub(crate) fn code<T>(r: Result<T, tonic::Status>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    }
}

pub(crate) fn assert_exhausted(status: &tonic::Status, limit: &str) {
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains(limit), "{limit}: {status:?}");
}

/// An upload the test keeps open: send the rest on `tx`, then drop it (or
/// abort `task`) to end it.
#[derive(Debug)]
pub(crate) struct HeldUpload {
    pub(crate) tx: mpsc::Sender<pb::UploadSessionRequest>,
    pub(crate) task: JoinHandle<Result<tonic::Response<pb::Session>, tonic::Status>>,
}

/// An upload of `header` with nothing in it: while the caller has an upload
/// in progress and `max_uploads_per_token` is 1 it is refused; otherwise it
/// takes the slot, is invalid (no chunk) and stores nothing.
async fn probe_upload(
    c: &Clients,
    header: &pb::SessionHeader,
    token: Option<&str>,
) -> tonic::Status {
    let probe = upload_messages(header.clone(), vec![], 1);
    let e = c
        .sessions
        .clone()
        .upload_session(req(tokio_stream::iter(probe), token))
        .await
        .expect_err("a probe never stores");
    if e.code() != Code::ResourceExhausted {
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    }
    e
}

/// Opens an upload as `token`, sends it `first` (a header, perhaps some
/// chunks), and returns once the client has handed them all over and the
/// server holds the upload's slot: the barrier for "the server is in the
/// middle of this upload". The server must run with
/// `max_uploads_per_token = 1`; a probe ([`probe_upload`]) is refused once
/// the slot is held. A probe can win the slot against the held upload's own
/// header; the upload is then refused, and opened again.
pub(crate) async fn hold_upload(
    c: &Clients,
    first: &[pb::UploadSessionRequest],
    token: Option<&str>,
) -> HeldUpload {
    use pb::upload_session_request::Part;
    let Some(Part::Header(header)) = first.first().and_then(|m| m.part.clone()) else {
        panic!("an upload starts with its header");
    };
    loop {
        let (tx, rx) = mpsc::channel(first.len().max(1));
        let mut sessions = c.sessions.clone();
        let own = token.map(str::to_string);
        let task = tokio::spawn(async move {
            sessions
                .upload_session(req(ReceiverStream::new(rx), own.as_deref()))
                .await
        });
        for m in first {
            // A send fails only if the upload was refused: seen below.
            let _ = tx.send(m.clone()).await;
        }
        let held = wait_until(
            Duration::from_secs(10),
            "the server holds the upload",
            async || {
                if task.is_finished() {
                    return Ok(false);
                }
                if tx.capacity() < tx.max_capacity() {
                    return Err("messages not yet taken".to_string());
                }
                let e = probe_upload(c, &header, token).await;
                if e.code() == Code::ResourceExhausted {
                    assert_exhausted(&e, "max_uploads_per_token");
                    Ok(true)
                } else {
                    Err(format!("{e:?}"))
                }
            },
        )
        .await;
        if held {
            return HeldUpload { tx, task };
        }
        let lost = task.await.expect("upload task").expect_err("refused");
        assert_exhausted(&lost, "max_uploads_per_token");
    }
}

/// Waits until the caller (`token`) has no upload in progress: a probe
/// takes the slot again.
pub(crate) async fn wait_for_upload_slot(
    c: &Clients,
    header: &pb::SessionHeader,
    token: Option<&str>,
) {
    wait_until(
        Duration::from_secs(10),
        "the server has let go of the upload",
        async || {
            let e = probe_upload(c, header, token).await;
            if e.code() == Code::InvalidArgument {
                Ok(())
            } else {
                Err(e)
            }
        },
    )
    .await;
}
