//! Retries that do not duplicate (issue 10, AIP-155 `request_id`): a
//! repeated request with the same id acts once and returns the first
//! result; another caller's same id acts on its own; the same id with
//! another request is refused.

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio_stream::Stream;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::{Code, Request, Response, Status, Streaming};
use trunkcal::remote::RetryPolicy;
use trunkcal_e2e::*;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::recipient_service_server::{RecipientService, RecipientServiceServer};
use trunkcal_proto::v1::session_service_server::{SessionService, SessionServiceServer};

use crate::support::*;

fn new_recipient(code: &str, sensors: &[String], request_id: &str) -> pb::CreateRecipientRequest {
    pb::CreateRecipientRequest {
        recipient: Some(pb::Recipient {
            external_code: code.into(),
            sensors: sensors
                .iter()
                .map(|s| pb::Sensor {
                    name: s.clone(),
                    site: String::new(),
                })
                .collect(),
            ..Default::default()
        }),
        request_id: request_id.into(),
    }
}

/// Sends `req` to `client.rpc` twice, as a client whose first reply was
/// lost: both replies.
macro_rules! twice {
    ($client:expr, $rpc:ident, $req:expr) => {{
        let req = $req;
        let first = $client.$rpc(req.clone()).await.expect("first call");
        let retry = $client.$rpc(req).await.expect("retry");
        (first.into_inner(), retry.into_inner())
    }};
}

/// INVALID_ARGUMENT naming `field`, saying the id was used for another request.
fn assert_reused(r: Result<impl std::fmt::Debug, tonic::Status>, field: &str) {
    let s = r.expect_err("a reused id with another request is refused");
    assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
    assert!(
        s.message().starts_with(&format!("{field}: ")) && s.message().contains("another request"),
        "{s:?}"
    );
}

/// Every mutating RPC with a request id, each sent twice (as a client whose
/// first reply was lost would): one recipient, one session, one job, one
/// activation with one audit event, one re-weighting job, one
/// recalibration request opened and resolved once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repeated_request_id_acts_once_and_returns_the_first_result() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let mut c = server.clients().await;
    let sim = recipient_sim(5);
    let sensors = sim.mocap.sensors().to_vec();

    // CreateRecipient: without the id the retry would be ALREADY_EXISTS.
    let create = new_recipient("RETRY-1", &sensors, "9b1e6c2a-rec");
    let (r, again) = twice!(c.recipients, create_recipient, create);
    assert_eq!(again, r);
    let all = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .recipients;
    assert_eq!(all.len(), 1);
    assert_reused(
        c.recipients
            .create_recipient(new_recipient("RETRY-2", &sensors, "9b1e6c2a-rec"))
            .await,
        "request_id",
    );
    let bad = c
        .recipients
        .create_recipient(new_recipient("RETRY-3", &sensors, "not a uuid"))
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(
        bad.message().starts_with("request_id: at most 64"),
        "{bad:?}"
    );

    // UploadSession: the whole stream again, the same header id.
    let mut h = header(&r.name, pb::SessionKind::Mocap, &sim.mocap);
    h.request_id = "9b1e6c2a-upload".into();
    let msgs = upload_messages(h.clone(), frames_pb(&sim.mocap), 4096);
    let s = c
        .sessions
        .upload_session(tokio_stream::iter(msgs.clone()))
        .await
        .unwrap()
        .into_inner();
    let s2 = c
        .sessions
        .upload_session(tokio_stream::iter(msgs.clone()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s2, s);
    // The same id with one frame fewer is another upload.
    let mut fewer = frames_pb(&sim.mocap);
    fewer.pop();
    assert_reused(
        c.sessions
            .upload_session(tokio_stream::iter(upload_messages(h, fewer, 4096)))
            .await,
        "request_id",
    );
    let sessions = c
        .sessions
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(sessions.len(), 1);

    // StartCalibration: one job queued.
    let start = pb::StartCalibrationRequest {
        parent: r.name.clone(),
        spec: Some(mocap_spec(&s.name)),
        request_id: "9b1e6c2a-fit".into(),
    };
    let (job, job2) = twice!(c.calibrations, start_calibration, start.clone());
    assert_eq!(job2.name, job.name);
    assert_eq!(list_jobs(&mut c, &r.name).await.len(), 1);
    let mut other = start;
    other.spec.as_mut().unwrap().training_trials = "0-3".into();
    assert_reused(c.calibrations.start_calibration(other).await, "request_id");
    let done = wait_for_job(&mut c, &job.name).await;
    assert_eq!(done.state(), pb::JobState::Succeeded, "{done:?}");

    // ActivateCalibration: one activation, one audit event.
    let activate = pb::ActivateCalibrationRequest {
        name: done.calibration.clone(),
        actor: "Dr Retry".into(),
        request_id: "9b1e6c2a-activate".into(),
        reason: "retried".into(),
    };
    let (a, a2) = twice!(c.calibrations, activate_calibration, activate);
    assert_eq!(a2, a);
    assert_eq!(a.activations.len(), 1);
    let audit = c
        .admin
        .list_audit_events(pb::ListAuditEventsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .events;
    let activations = audit.iter().filter(|e| e.action == "activate_calibration");
    assert_eq!(activations.count(), 1, "{audit:?}");

    // The drift actions: a re-weighting job, a recalibration request opened
    // (a second open one would be ALREADY_EXISTS) and resolved (twice would
    // be FAILED_PRECONDITION).
    let reweight = pb::ReweightCalibrationRequest {
        name: done.calibration.clone(),
        exclude_sensors: vec![sensors[0].clone()],
        request_id: "9b1e6c2a-reweight".into(),
    };
    let (rw, rw2) = twice!(c.drift, reweight_calibration, reweight);
    assert_eq!(rw2.name, rw.name);
    assert_eq!(list_jobs(&mut c, &r.name).await.len(), 2);
    let ask = pb::RequestRecalibrationRequest {
        recipient: r.name.clone(),
        reason: "module slipped".into(),
        request_id: "9b1e6c2a-ask".into(),
    };
    let (q, q2) = twice!(c.drift, request_recalibration, ask);
    assert_eq!(q2, q);
    let resolve = pb::ResolveRecalibrationRequestRequest {
        name: q.name.clone(),
        resolution: "refit at the clinic".into(),
        activate: false,
        request_id: "9b1e6c2a-resolve".into(),
    };
    let (done_q, done_q2) = twice!(c.drift, resolve_recalibration_request, resolve);
    assert_eq!(done_q2, done_q);
    assert_eq!(done_q.state(), pb::RecalibrationRequestState::Resolved);
    let requests = c
        .drift
        .list_recalibration_requests(pb::ListRecalibrationRequestsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .requests;
    assert_eq!(requests.len(), 1);
    server.stop().await;
}

/// Ids are the caller's own: another token's identical request with the
/// same id is not answered with the first token's recipient, and a
/// different one with that id acts on its own.
#[tokio::test]
async fn another_callers_request_id_acts_separately() {
    let server = TestServer::setup().auth().start().await;
    let mut c = server.clients().await;
    let (a, b) = (server.admin_token().await, server.admin_token().await);
    let sensors = vec!["s1".to_string(), "s2".to_string()];
    let id = "5f0c1d2e-shared";
    let first = c
        .recipients
        .create_recipient(req(new_recipient("CALLER-A", &sensors, id), Some(&a)))
        .await
        .unwrap()
        .into_inner();
    // B's identical request is B's own: it acts, and meets A's code.
    let same = c
        .recipients
        .create_recipient(req(new_recipient("CALLER-A", &sensors, id), Some(&b)))
        .await
        .unwrap_err();
    assert_eq!(same.code(), Code::AlreadyExists, "{same:?}");
    let own = c
        .recipients
        .create_recipient(req(new_recipient("CALLER-B", &sensors, id), Some(&b)))
        .await
        .unwrap()
        .into_inner();
    assert_ne!(own.name, first.name);
    // A's retry still gets A's recipient.
    let again = c
        .recipients
        .create_recipient(req(new_recipient("CALLER-A", &sensors, id), Some(&a)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again, first);
    server.stop().await;
}

/// RecipientService and SessionService in front of the real server: they
/// forward CreateRecipient and UploadSession, then lose the first `lose`
/// replies (UNAVAILABLE, as a connection that broke after the server
/// committed), recording every attempt's request id; GetRecipient is
/// forwarded as is.
#[derive(Clone)]
struct Lossy {
    upstream: Clients,
    lose: Arc<Mutex<u32>>,
    seen: Arc<Mutex<Vec<String>>>,
}

impl Lossy {
    /// `reply`, unless a loss is due.
    fn deliver<T>(&self, reply: Response<T>) -> Result<Response<T>, Status> {
        let mut lose = self.lose.lock().unwrap();
        if *lose > 0 {
            *lose -= 1;
            return Err(Status::unavailable("the reply was lost (test proxy)"));
        }
        Ok(reply)
    }
}

fn unimplemented<T>() -> Result<Response<T>, Status> {
    Err(Status::unimplemented("test proxy"))
}

#[tonic::async_trait]
impl RecipientService for Lossy {
    async fn create_recipient(
        &self,
        req: Request<pb::CreateRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        let req = req.into_inner();
        self.seen.lock().unwrap().push(req.request_id.clone());
        let reply = self
            .upstream
            .recipients
            .clone()
            .create_recipient(req)
            .await?;
        self.deliver(reply)
    }

    async fn get_recipient(
        &self,
        req: Request<pb::GetRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        let req = req.into_inner();
        self.upstream.recipients.clone().get_recipient(req).await
    }

    async fn list_recipients(
        &self,
        _: Request<pb::ListRecipientsRequest>,
    ) -> Result<Response<pb::ListRecipientsResponse>, Status> {
        unimplemented()
    }

    async fn update_recipient(
        &self,
        _: Request<pb::UpdateRecipientRequest>,
    ) -> Result<Response<pb::Recipient>, Status> {
        unimplemented()
    }

    async fn delete_recipient(
        &self,
        _: Request<pb::DeleteRecipientRequest>,
    ) -> Result<Response<()>, Status> {
        unimplemented()
    }
}

type FrameStream =
    Pin<Box<dyn Stream<Item = Result<pb::ReadSessionFramesResponse, Status>> + Send>>;

#[tonic::async_trait]
impl SessionService for Lossy {
    async fn upload_session(
        &self,
        req: Request<Streaming<pb::UploadSessionRequest>>,
    ) -> Result<Response<pb::Session>, Status> {
        use pb::upload_session_request::Part;
        let mut inbound = req.into_inner();
        let mut msgs = Vec::new();
        while let Some(m) = inbound.message().await? {
            msgs.push(m);
        }
        if let Some(Part::Header(h)) = msgs.first().and_then(|m| m.part.as_ref()) {
            self.seen.lock().unwrap().push(h.request_id.clone());
        }
        let upstream = self.upstream.sessions.clone();
        let reply = upstream
            .clone()
            .upload_session(tokio_stream::iter(msgs))
            .await?;
        self.deliver(reply)
    }

    async fn get_session(
        &self,
        _: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        unimplemented()
    }

    async fn list_sessions(
        &self,
        _: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        unimplemented()
    }

    type ReadSessionFramesStream = FrameStream;

    async fn read_session_frames(
        &self,
        _: Request<pb::ReadSessionFramesRequest>,
    ) -> Result<Response<FrameStream>, Status> {
        unimplemented()
    }
}

/// The client library's retries: after lost replies it sends the same id
/// again and gets the one recipient the first attempt made; it gives up
/// after `max_attempts`, and each logical request has its own id.
#[tokio::test]
async fn the_client_retries_unavailable_with_the_same_request_id() {
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(&dir.path().join("t.db")).await;
    let mut c = server.clients().await;
    let seen = Arc::new(Mutex::new(Vec::new()));
    let lose = Arc::new(Mutex::new(2));
    let proxy = Lossy {
        upstream: c.clone(),
        lose: lose.clone(),
        seen: seen.clone(),
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let serving = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(RecipientServiceServer::new(proxy.clone()))
            .add_service(SessionServiceServer::new(proxy))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    let client = trunkcal::Client::connect(&url, Duration::from_secs(5))
        .await
        .unwrap()
        .with_retry(RetryPolicy {
            max_attempts: 3,
            initial_backoff: Duration::from_millis(1),
            max_backoff: Duration::from_millis(4),
        });
    let new = |code: &str| trunkcal::remote::NewRecipient {
        external_code: code.into(),
        sensors: vec![("s1".into(), String::new())],
        ..Default::default()
    };

    // Two replies lost, the third attempt answered: the first attempt's recipient.
    let made = client.create_recipient(new("LOSSY-1")).await.unwrap();
    let first: Vec<String> = std::mem::take(&mut *seen.lock().unwrap());
    assert_eq!(first.len(), 3, "{first:?}");
    assert!(
        !first[0].is_empty() && first.iter().all(|id| *id == first[0]),
        "{first:?}"
    );
    let all = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .recipients;
    assert_eq!(all, vec![made]);

    // Every reply lost: UNAVAILABLE after three attempts, all with one new id;
    // the first attempt's recipient is stored, once.
    *lose.lock().unwrap() = 3;
    let e = client.create_recipient(new("LOSSY-2")).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::Unavailable), "{e}");
    let second: Vec<String> = std::mem::take(&mut *seen.lock().unwrap());
    assert_eq!(second.len(), 3, "{second:?}");
    assert!(second.iter().all(|id| *id == second[0]), "{second:?}");
    assert_ne!(second[0], first[0], "one id per logical request");
    let codes: Vec<String> = c
        .recipients
        .list_recipients(pb::ListRecipientsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .recipients
        .into_iter()
        .map(|r| r.external_code)
        .collect();
    assert_eq!(codes.len(), 2, "{codes:?}");
    assert!(codes.contains(&"LOSSY-2".to_string()), "{codes:?}");

    // An upload whose reply is lost is sent again whole, with the same id:
    // one session.
    let sim = recipient_sim(7);
    let sensors: Vec<(String, String)> = sim
        .mocap
        .sensors()
        .iter()
        .map(|s| (s.clone(), String::new()))
        .collect();
    let r = client
        .create_recipient(trunkcal::remote::NewRecipient {
            external_code: "LOSSY-3".into(),
            sensors,
            ..Default::default()
        })
        .await
        .unwrap();
    seen.lock().unwrap().clear();
    *lose.lock().unwrap() = 1;
    let opts = trunkcal::remote::UploadOptions {
        sample_rate_hz: Some(100.0),
        ..Default::default()
    };
    let uploaded = client
        .upload_session(
            &r.name,
            pb::SessionKind::Mocap,
            &sim.mocap,
            &opts,
            |_, _| {},
        )
        .await
        .unwrap();
    let ids: Vec<String> = std::mem::take(&mut *seen.lock().unwrap());
    assert_eq!(ids.len(), 2, "{ids:?}");
    assert!(!ids[0].is_empty() && ids[1] == ids[0], "{ids:?}");
    let stored = c
        .sessions
        .list_sessions(pb::ListSessionsRequest {
            parent: r.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(stored, vec![uploaded]);
    serving.abort();
    server.stop().await;
}
