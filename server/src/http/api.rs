//! The dashboard's JSON API. Each handler authenticates the bearer token
//! with the same [`AuthMode`](crate::auth::AuthMode) the gRPC auth layer
//! uses, builds the `tonic::Request` a gRPC client would send (the
//! principal in its extensions, as the layer puts it), calls the service
//! method itself and writes its reply as JSON ([`super::json`]); a refusal
//! is the service's own status, mapped to HTTP in
//! [`crate::api::error::http_status`]. Scope, roles, validation, page
//! tokens and idempotency are therefore the gRPC API's, not a copy.

use axum::Router;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::routing::{get, post};
use futures::future::join_all;
use http::{HeaderMap, HeaderValue, Response, Uri, header};
use serde::Deserialize;
use serde_json::{Value, json};
use tonic::Status;
use trunkcal_proto::v1 as pb;
use trunkcal_proto::v1::calibration_service_server::CalibrationService;
use trunkcal_proto::v1::drift_service_server::DriftService;
use trunkcal_proto::v1::job_service_server::JobService;
use trunkcal_proto::v1::recipient_service_server::RecipientService;
use trunkcal_proto::v1::session_service_server::SessionService;

use super::assets::secure;
use super::{Web, json};
use crate::api::error::{ApiError, http_status, invalid};
use crate::api::{
    CalibrationsService, DriftsService, JobsService, RecipientsService, SessionsService,
};
use crate::auth::Principal;
use crate::store::TokenScope;

/// The largest request body the API reads: its bodies are a reason and a
/// few names, far below this.
const MAX_BODY_BYTES: usize = 16 * 1024;

/// A refusal: the service's status, or a body too large to read.
#[derive(Debug)]
pub(super) enum Failure {
    Status(Status),
    /// HTTP's own 413: no gRPC call was made.
    TooLarge,
}

impl From<Status> for Failure {
    fn from(s: Status) -> Self {
        Failure::Status(s)
    }
}

impl From<ApiError> for Failure {
    fn from(e: ApiError) -> Self {
        Failure::Status(e.into())
    }
}

impl axum::response::IntoResponse for Failure {
    fn into_response(self) -> axum::response::Response {
        let (http, code, message) = match self {
            Failure::Status(s) => {
                let (http, code) = http_status(&s);
                (http, code, s.message().to_string())
            }
            Failure::TooLarge => (
                http::StatusCode::PAYLOAD_TOO_LARGE,
                "RESOURCE_EXHAUSTED",
                format!("request body: more than {MAX_BODY_BYTES} bytes"),
            ),
        };
        let mut res = reply(json!({"error": {"code": code, "message": message}}));
        *res.status_mut() = http;
        res
    }
}

type Reply = Result<Response<Body>, Failure>;

fn reply(v: Value) -> Response<Body> {
    let mut res = Response::new(Body::from(v.to_string()));
    let h = res.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    // Patient data: never kept by a browser or a proxy.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    secure(h);
    res
}

impl Web {
    /// The caller, as the auth layer would establish it. The dashboard is
    /// for clinicians and admins: a device (recipient) token is refused
    /// here, before any service, with a message saying which token to use.
    async fn principal(&self, headers: &HeaderMap) -> Result<Principal, Failure> {
        let header = headers
            .get(header::AUTHORIZATION)
            .map(|v| v.as_bytes().to_vec());
        let p = self
            .auth
            .authenticate(header.as_deref())
            .await
            .map_err(ApiError::from)?;
        if let TokenScope::Recipient(_) = p.scope {
            return Err(ApiError::PermissionDenied(
                "this is a device token; the dashboard needs a clinician or admin token".into(),
            )
            .into());
        }
        Ok(p)
    }

    fn recipients(&self) -> RecipientsService {
        RecipientsService::new(self.api.clone())
    }
    fn calibrations(&self) -> CalibrationsService {
        CalibrationsService::new(self.api.clone())
    }
    fn drift(&self) -> DriftsService {
        DriftsService::new(self.api.clone())
    }
    fn sessions(&self) -> SessionsService {
        SessionsService::new(self.api.clone())
    }
    fn jobs(&self) -> JobsService {
        JobsService::new(self.api.clone())
    }
}

/// The request a gRPC client would send, from this principal.
fn req<T>(p: &Principal, msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.extensions_mut().insert(p.clone());
    r
}

/// The query string's parameters; a repeated one keeps its last value.
fn query(uri: &Uri) -> std::collections::HashMap<String, String> {
    form_urlencoded::parse(uri.query().unwrap_or("").as_bytes())
        .into_owned()
        .collect()
}

/// `page_size` from the query: absent means the service's default.
fn page_size(q: &std::collections::HashMap<String, String>) -> Result<i32, Failure> {
    match q.get("page_size") {
        None => Ok(0),
        Some(v) => v
            .parse()
            .map_err(|_| invalid("page_size", format!("{v:?} is not a whole number")).into()),
    }
}

fn page_token(q: &std::collections::HashMap<String, String>) -> String {
    q.get("page_token").cloned().unwrap_or_default()
}

/// A JSON body of at most [`MAX_BODY_BYTES`] (read no further), every
/// field known.
async fn body<T: for<'de> Deserialize<'de>>(b: Body) -> Result<T, Failure> {
    let bytes = axum::body::to_bytes(b, MAX_BODY_BYTES)
        .await
        .map_err(|_| Failure::TooLarge)?;
    serde_json::from_slice(&bytes).map_err(|e| invalid("body", e).into())
}

fn recipient_name(id: &str) -> String {
    format!("recipients/{id}")
}

fn calibration_name(id: &str, version: &str) -> String {
    format!("recipients/{id}/calibrations/{version}")
}

/// Who is signed in: the page shows it and refuses a device token.
async fn me(State(web): State<Web>, headers: HeaderMap) -> Reply {
    let p = web.principal(&headers).await?;
    let (role, clinic) = match &p.scope {
        TokenScope::Admin => ("ROLE_ADMIN", String::new()),
        TokenScope::Clinic(c) => ("ROLE_CLINICIAN", format!("clinics/{c}")),
        TokenScope::Recipient(_) => unreachable!("refused in principal()"),
    };
    Ok(reply(
        json!({"actor": p.actor, "role": role, "clinic": clinic}),
    ))
}

/// One row of the recipients table: the recipient and, from the same
/// services the recipient's page uses, its drift verdict per sensor, the
/// active version's activation, open recalibration requests and the last
/// wear upload. A part the service refuses carries the refusal instead.
async fn overview(web: &Web, p: &Principal, r: pb::Recipient) -> Value {
    let refused = |s: Status| json!({"error": s.message()});
    let drift = async {
        if r.active_calibration_version == 0 {
            return Value::Null;
        }
        let m = pb::GetDriftReportRequest {
            recipient: r.name.clone(),
            ..Default::default()
        };
        match web.drift().get_drift_report(req(p, m)).await {
            Ok(rep) => {
                let rep = rep.into_inner();
                json!({
                    "sensors": rep.sensors.iter().map(|s| json!({
                        "sensor": s.sensor,
                        "state": pb::DriftState::try_from(s.state).map(|e| e.as_str_name()).unwrap_or("DRIFT_STATE_UNSPECIFIED"),
                    })).collect::<Vec<_>>(),
                    "recommend_recalibration": rep.recommend_recalibration,
                    "reason": rep.reason,
                })
            }
            Err(s) => refused(s),
        }
    };
    let active = async {
        if r.active_calibration_version == 0 {
            return Value::Null;
        }
        let m = pb::GetCalibrationRequest {
            name: format!("{}/calibrations/{}", r.name, r.active_calibration_version),
        };
        match web.calibrations().get_calibration(req(p, m)).await {
            Ok(c) => {
                let c = c.into_inner();
                let last = c
                    .activations
                    .iter()
                    .max_by_key(|a| a.activate_time.as_ref().map(|t| (t.seconds, t.nanos)));
                json!({
                    "version": c.version,
                    "create_time": json::time(c.create_time.as_ref()),
                    "activate_time": json::time(last.and_then(|a| a.activate_time.as_ref())),
                    "activated_by": last.map(|a| a.actor.clone()).unwrap_or_default(),
                })
            }
            Err(s) => refused(s),
        }
    };
    let requests = async {
        let m = pb::ListRecalibrationRequestsRequest {
            parent: r.name.clone(),
            open_only: true,
            page_size: 100,
            ..Default::default()
        };
        match web.drift().list_recalibration_requests(req(p, m)).await {
            Ok(l) => json!(l.get_ref().requests.len()),
            Err(s) => refused(s),
        }
    };
    let wear = async {
        let m = pb::ListSessionsRequest {
            parent: r.name.clone(),
            kind: pb::SessionKind::Wear as i32,
            page_size: 1,
            ..Default::default()
        };
        match web.sessions().list_sessions(req(p, m)).await {
            Ok(l) => json::time(
                l.get_ref()
                    .sessions
                    .first()
                    .and_then(|s| s.recorded_at.as_ref()),
            ),
            Err(s) => refused(s),
        }
    };
    let (drift, active, requests, wear) = futures::join!(drift, active, requests, wear);
    json!({
        "recipient": json::recipient(&r),
        "drift": drift,
        "active": active,
        "open_requests": requests,
        "last_wear": wear,
    })
}

async fn recipients(State(web): State<Web>, headers: HeaderMap, uri: Uri) -> Reply {
    let p = web.principal(&headers).await?;
    let q = query(&uri);
    let m = pb::ListRecipientsRequest {
        page_size: page_size(&q)?,
        page_token: page_token(&q),
    };
    let page = web
        .recipients()
        .list_recipients(req(&p, m))
        .await?
        .into_inner();
    let rows = join_all(page.recipients.into_iter().map(|r| overview(&web, &p, r))).await;
    Ok(reply(
        json!({"recipients": rows, "next_page_token": page.next_page_token}),
    ))
}

async fn recipient(State(web): State<Web>, headers: HeaderMap, Path(id): Path<String>) -> Reply {
    let p = web.principal(&headers).await?;
    let m = pb::GetRecipientRequest {
        name: recipient_name(&id),
    };
    let r = web.recipients().get_recipient(req(&p, m)).await?;
    Ok(reply(json::recipient(r.get_ref())))
}

async fn history(
    State(web): State<Web>,
    headers: HeaderMap,
    Path(id): Path<String>,
    uri: Uri,
) -> Reply {
    let p = web.principal(&headers).await?;
    let q = query(&uri);
    let m = pb::ListCalibrationHistoryRequest {
        parent: recipient_name(&id),
        page_size: page_size(&q)?,
        page_token: page_token(&q),
        ..Default::default()
    };
    let h = web
        .drift()
        .list_calibration_history(req(&p, m))
        .await?
        .into_inner();
    Ok(reply(json!({
        "entries": h.entries.iter().map(json::history_entry).collect::<Vec<_>>(),
        "next_page_token": h.next_page_token,
    })))
}

async fn drift(State(web): State<Web>, headers: HeaderMap, Path(id): Path<String>) -> Reply {
    let p = web.principal(&headers).await?;
    let m = pb::GetDriftReportRequest {
        recipient: recipient_name(&id),
        ..Default::default()
    };
    let r = web.drift().get_drift_report(req(&p, m)).await?;
    Ok(reply(json::drift_report(r.get_ref())))
}

async fn advice(State(web): State<Web>, headers: HeaderMap, Path(id): Path<String>) -> Reply {
    let p = web.principal(&headers).await?;
    let m = pb::GetRecalibrationAdviceRequest {
        recipient: recipient_name(&id),
    };
    let a = web.drift().get_recalibration_advice(req(&p, m)).await?;
    Ok(reply(json::advice(a.get_ref())))
}

async fn sessions(
    State(web): State<Web>,
    headers: HeaderMap,
    Path(id): Path<String>,
    uri: Uri,
) -> Reply {
    let p = web.principal(&headers).await?;
    let q = query(&uri);
    let m = pb::ListSessionsRequest {
        parent: recipient_name(&id),
        page_size: page_size(&q)?,
        page_token: page_token(&q),
        ..Default::default()
    };
    let l = web.sessions().list_sessions(req(&p, m)).await?.into_inner();
    Ok(reply(json!({
        "sessions": l.sessions.iter().map(json::session).collect::<Vec<_>>(),
        "next_page_token": l.next_page_token,
    })))
}

async fn requests(
    State(web): State<Web>,
    headers: HeaderMap,
    Path(id): Path<String>,
    uri: Uri,
) -> Reply {
    let p = web.principal(&headers).await?;
    let q = query(&uri);
    let m = pb::ListRecalibrationRequestsRequest {
        parent: recipient_name(&id),
        open_only: q.get("open_only").is_some_and(|v| v == "true"),
        page_size: page_size(&q)?,
        page_token: page_token(&q),
    };
    let l = web
        .drift()
        .list_recalibration_requests(req(&p, m))
        .await?
        .into_inner();
    Ok(reply(json!({
        "requests": l.requests.iter().map(json::recalibration_request).collect::<Vec<_>>(),
        "next_page_token": l.next_page_token,
    })))
}

/// `POST …/calibrations/{v}/activate`:
/// `{"actor": "…", "reason": "…", "request_id": "…"}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActivateBody {
    #[serde(default)]
    actor: String,
    #[serde(default)]
    reason: String,
    #[serde(default)]
    request_id: String,
}

async fn activate(
    State(web): State<Web>,
    headers: HeaderMap,
    Path((id, version)): Path<(String, String)>,
    raw: Body,
) -> Reply {
    let p = web.principal(&headers).await?;
    let b: ActivateBody = body(raw).await?;
    let m = pb::ActivateCalibrationRequest {
        name: calibration_name(&id, &version),
        actor: b.actor,
        request_id: b.request_id,
        reason: b.reason,
    };
    let c = web.calibrations().activate_calibration(req(&p, m)).await?;
    Ok(reply(json::calibration(c.get_ref())))
}

/// `POST …/calibrations/{v}/reweight`: `{"exclude_sensors": […]}`; the job.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReweightBody {
    exclude_sensors: Vec<String>,
    #[serde(default)]
    request_id: String,
}

async fn reweight(
    State(web): State<Web>,
    headers: HeaderMap,
    Path((id, version)): Path<(String, String)>,
    raw: Body,
) -> Reply {
    let p = web.principal(&headers).await?;
    let b: ReweightBody = body(raw).await?;
    let m = pb::ReweightCalibrationRequest {
        name: calibration_name(&id, &version),
        exclude_sensors: b.exclude_sensors,
        request_id: b.request_id,
    };
    let j = web.drift().reweight_calibration(req(&p, m)).await?;
    Ok(reply(json::job(j.get_ref())))
}

/// `GET …/calibrations/{v}/review`: the candidate against the active one.
async fn review(
    State(web): State<Web>,
    headers: HeaderMap,
    Path((id, version)): Path<(String, String)>,
) -> Reply {
    let p = web.principal(&headers).await?;
    let m = pb::ReviewCalibrationRequest {
        name: calibration_name(&id, &version),
    };
    let r = web.drift().review_calibration(req(&p, m)).await?;
    Ok(reply(json::review(r.get_ref())))
}

/// `GET …/compare?a={v}&b={v}`: two versions of the recipient.
async fn compare(
    State(web): State<Web>,
    headers: HeaderMap,
    Path(id): Path<String>,
    uri: Uri,
) -> Reply {
    let p = web.principal(&headers).await?;
    let q = query(&uri);
    let version = |k: &str| {
        q.get(k)
            .map(|v| calibration_name(&id, v))
            .unwrap_or_default()
    };
    let m = pb::CompareCalibrationsRequest {
        a: version("a"),
        b: version("b"),
    };
    let c = web.drift().compare_calibrations(req(&p, m)).await?;
    Ok(reply(json::comparison(c.get_ref())))
}

/// `POST …/requests/{rid}/resolve`: `{"resolution": "…", "activate": bool}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ResolveBody {
    resolution: String,
    #[serde(default)]
    activate: bool,
    #[serde(default)]
    request_id: String,
}

async fn resolve(
    State(web): State<Web>,
    headers: HeaderMap,
    Path((id, rid)): Path<(String, String)>,
    raw: Body,
) -> Reply {
    let p = web.principal(&headers).await?;
    let b: ResolveBody = body(raw).await?;
    let m = pb::ResolveRecalibrationRequestRequest {
        name: format!("recipients/{id}/recalibrationRequests/{rid}"),
        resolution: b.resolution,
        activate: b.activate,
        request_id: b.request_id,
    };
    let r = web
        .drift()
        .resolve_recalibration_request(req(&p, m))
        .await?;
    Ok(reply(json::recalibration_request(r.get_ref())))
}

/// `GET /api/v1/jobs/{id}`: a re-weighting's progress.
async fn job(State(web): State<Web>, headers: HeaderMap, Path(id): Path<String>) -> Reply {
    let p = web.principal(&headers).await?;
    let m = pb::GetJobRequest {
        name: format!("jobs/{id}"),
    };
    let j = web.jobs().get_job(req(&p, m)).await?;
    Ok(reply(json::job(j.get_ref())))
}

/// Anything else under `/api/v1/`: a JSON 404, not the page.
async fn unknown(uri: Uri) -> Failure {
    ApiError::NotFound(format!("no API endpoint {}", uri.path())).into()
}

pub(super) fn routes(web: Web) -> Router {
    Router::new()
        .route("/api/v1/me", get(me))
        .route("/api/v1/recipients", get(recipients))
        .route("/api/v1/recipients/{id}", get(recipient))
        .route("/api/v1/recipients/{id}/history", get(history))
        .route("/api/v1/recipients/{id}/drift", get(drift))
        .route("/api/v1/recipients/{id}/advice", get(advice))
        .route("/api/v1/recipients/{id}/sessions", get(sessions))
        .route("/api/v1/recipients/{id}/requests", get(requests))
        .route(
            "/api/v1/recipients/{id}/calibrations/{version}/activate",
            post(activate),
        )
        .route(
            "/api/v1/recipients/{id}/calibrations/{version}/reweight",
            post(reweight),
        )
        .route(
            "/api/v1/recipients/{id}/calibrations/{version}/review",
            get(review),
        )
        .route("/api/v1/recipients/{id}/compare", get(compare))
        .route(
            "/api/v1/recipients/{id}/requests/{rid}/resolve",
            post(resolve),
        )
        .route("/api/v1/jobs/{id}", get(job))
        .route("/api/v1/{*rest}", get(unknown).post(unknown))
        .with_state(web)
}
