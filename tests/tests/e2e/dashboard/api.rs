//! Every JSON endpoint of the dashboard against a real server: who may
//! call it (the gRPC API's scope, unchanged: another clinic's recipient is
//! "not found"), bad input (unknown and malformed ids, bad page tokens,
//! malformed and oversized bodies), actions seen over gRPC, and the page's
//! assets (content types, ETags).

use serde_json::json;
use trunkcal_proto::v1 as pb;

use super::World;

/// What a refusal must look like: the status, the gRPC code in the body,
/// and a message.
#[track_caller]
fn refused(r: &trunkcal_e2e::HttpReply, status: u16, code: &str) -> String {
    assert_eq!(r.status, status, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/json"));
    let v = r.json();
    assert_eq!(v["error"]["code"], code, "{v}");
    let m = v["error"]["message"]
        .as_str()
        .expect("a message")
        .to_string();
    assert!(!m.is_empty());
    m
}

/// A call that must be refused and change nothing: method, path, token,
/// body, HTTP status, gRPC code, and what the message must say.
type Refusal<'a> = (
    &'a str,
    &'a str,
    Option<&'a str>,
    Option<&'a serde_json::Value>,
    u16,
    &'a str,
    &'a str,
);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_endpoint_answers_as_grpc_would_to_each_caller() {
    let mut w = World::build(8).await;
    let r = World::id(&w.drifting.name).to_string();
    let rq = World::id(&w.request).to_string();
    let reads = [
        format!("/api/v1/recipients/{r}"),
        format!("/api/v1/recipients/{r}/history"),
        format!("/api/v1/recipients/{r}/drift"),
        format!("/api/v1/recipients/{r}/advice"),
        format!("/api/v1/recipients/{r}/sessions"),
        format!("/api/v1/recipients/{r}/requests"),
        format!("/api/v1/recipients/{r}/calibrations/2/review"),
        format!("/api/v1/recipients/{r}/compare?a=1&b=2"),
    ];
    let wrong = "tcal_0000000000000000000000000000000000000000000000000000000000000000";
    for path in reads
        .iter()
        .map(String::as_str)
        .chain(["/api/v1/me", "/api/v1/recipients"])
    {
        let m = refused(
            &w.api("GET", path, None, None).await,
            401,
            "UNAUTHENTICATED",
        );
        assert!(m.contains("no bearer token"), "{path}: {m}");
        let m = refused(
            &w.api("GET", path, Some(wrong), None).await,
            401,
            "UNAUTHENTICATED",
        );
        assert!(m.contains("unknown token"), "{path}: {m}");
        let m = refused(
            &w.api("GET", path, Some(&w.device), None).await,
            403,
            "PERMISSION_DENIED",
        );
        assert!(m.contains("device token"), "{path}: {m}");
        for t in [&w.north, &w.admin] {
            let ok = w.api("GET", path, Some(t), None).await;
            assert_eq!(ok.status, 200, "{path}: {}", ok.text());
            assert_eq!(ok.header("cache-control"), Some("no-store"), "{path}");
            ok.json();
        }
    }
    // The other clinic's clinician: every read of this recipient is "not
    // found", worded as for an id that does not exist.
    for path in &reads {
        let m = refused(
            &w.api("GET", path, Some(&w.south), None).await,
            404,
            "NOT_FOUND",
        );
        assert!(m.contains(&r), "{path}: {m}");
    }
    // Who is signed in.
    let me = w
        .api("GET", "/api/v1/me", Some(&w.north), None)
        .await
        .json();
    assert_eq!(me["role"], "ROLE_CLINICIAN", "{me}");
    assert!(
        me["clinic"].as_str().unwrap().starts_with("clinics/"),
        "{me}"
    );
    assert_eq!(
        w.api("GET", "/api/v1/me", Some(&w.admin), None)
            .await
            .json()["role"],
        "ROLE_ADMIN"
    );

    // The table: each clinic its own recipients, the admin all; paged with
    // the gRPC page tokens.
    let codes = |v: serde_json::Value| -> Vec<String> {
        let mut c: Vec<String> = v["recipients"]
            .as_array()
            .unwrap()
            .iter()
            .map(|row| {
                row["recipient"]["external_code"]
                    .as_str()
                    .unwrap()
                    .to_string()
            })
            .collect();
        c.sort();
        c
    };
    assert_eq!(
        codes(
            w.api("GET", "/api/v1/recipients", Some(&w.north), None)
                .await
                .json()
        ),
        ["N-0001", "N-0002"]
    );
    assert_eq!(
        codes(
            w.api("GET", "/api/v1/recipients", Some(&w.south), None)
                .await
                .json()
        ),
        ["S-0001"]
    );
    assert_eq!(
        codes(
            w.api("GET", "/api/v1/recipients", Some(&w.admin), None)
                .await
                .json()
        )
        .len(),
        3
    );
    let first = w
        .api(
            "GET",
            "/api/v1/recipients?page_size=1",
            Some(&w.north),
            None,
        )
        .await
        .json();
    let next = first["next_page_token"].as_str().unwrap().to_string();
    assert!(!next.is_empty(), "{first}");
    let second = w
        .api(
            "GET",
            &format!("/api/v1/recipients?page_size=1&page_token={next}"),
            Some(&w.north),
            None,
        )
        .await
        .json();
    let mut both = codes(first);
    both.extend(codes(second));
    both.sort();
    assert_eq!(both, ["N-0001", "N-0002"]);
    // A row carries the drift verdict per sensor and the open request.
    let rows = w
        .api("GET", "/api/v1/recipients", Some(&w.north), None)
        .await
        .json();
    let row = rows["recipients"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["recipient"]["external_code"] == "N-0001")
        .unwrap()
        .clone();
    assert_eq!(
        row["drift"]["sensors"].as_array().unwrap().len(),
        6,
        "{row}"
    );
    assert_eq!(row["open_requests"], 1, "{row}");
    assert_eq!(row["active"]["version"], 1, "{row}");
    assert!(row["last_wear"].is_string(), "{row}");

    // Every refusal that must change nothing, as a table: the gRPC
    // service's own validation and scope, and the API's body checks.
    let fresh = World::id(&w.fresh.name).to_string();
    let southern = World::id(&w.southern.name).to_string();
    let activate = format!("/api/v1/recipients/{r}/calibrations/2/activate");
    let reweight = format!("/api/v1/recipients/{r}/calibrations/1/reweight");
    let resolve = format!("/api/v1/recipients/{r}/requests/{rq}/resolve");
    let body = json!({"actor": "Dr North", "reason": "v1 drifted; re-weighted until the lab"});
    let resolution = json!({"resolution": "re-weighted without the moved module"});
    let without = json!({"exclude_sensors": [w.jumped]});
    let (north, south, device) = (
        Some(w.north.as_str()),
        Some(w.south.as_str()),
        Some(w.device.as_str()),
    );
    let v99 = format!("/api/v1/recipients/{r}/calibrations/99/activate");
    let vtwo = format!("/api/v1/recipients/{r}/calibrations/two/activate");
    let pages = format!("/api/v1/recipients?page_size=1&page_token={next}");
    let garbage = format!("/api/v1/recipients/{r}/sessions?page_token=garbage");
    let drift_of_fresh = format!("/api/v1/recipients/{fresh}/drift");
    let southern_get = format!("/api/v1/recipients/{southern}");
    let typo = json!({"actor": "x", "reson": "typo"});
    let huge = json!({"actor": "x".repeat(20_000)});
    let long_reason = json!({"actor": "x", "reason": "y".repeat(3000)});
    let bad_sensor = json!({"exclude_sensors": ["nope"]});
    #[rustfmt::skip]
    let table: &[Refusal<'_>] = &[
        ("GET", "/api/v1/recipients/0123456789abcdef0123456789abcdef", north, None, 404, "NOT_FOUND", "not found"),
        ("GET", "/api/v1/recipients/not%20an%20id", north, None, 400, "INVALID_ARGUMENT", "name: "),
        ("GET", "/api/v1/no-such-endpoint", north, None, 404, "NOT_FOUND", "no API endpoint"),
        // The first clinic's page token is not the second's.
        ("GET", &pages, south, None, 400, "INVALID_ARGUMENT", "page_token: "),
        ("GET", "/api/v1/recipients?page_token=garbage", north, None, 400, "INVALID_ARGUMENT", "page_token: "),
        ("GET", "/api/v1/recipients?page_size=many", north, None, 400, "INVALID_ARGUMENT", "page_size: "),
        ("GET", &garbage, north, None, 400, "INVALID_ARGUMENT", "page_token: "),
        // A recipient without versions: no drift to judge, said so.
        ("GET", &drift_of_fresh, north, None, 400, "FAILED_PRECONDITION", ""),
        ("GET", &southern_get, north, None, 404, "NOT_FOUND", &southern),
        ("POST", &activate, device, Some(&body), 403, "PERMISSION_DENIED", "device token"),
        ("POST", &activate, south, Some(&body), 404, "NOT_FOUND", &r),
        ("POST", &v99, north, Some(&body), 404, "NOT_FOUND", "not found"),
        ("POST", &vtwo, north, Some(&body), 400, "INVALID_ARGUMENT", "name: "),
        ("POST", &activate, north, Some(&typo), 400, "INVALID_ARGUMENT", "reson"),
        ("POST", &activate, north, Some(&huge), 413, "RESOURCE_EXHAUSTED", "16384"),
        ("POST", &activate, north, Some(&long_reason), 400, "INVALID_ARGUMENT", "reason: at most 2000 bytes"),
        ("POST", &reweight, north, Some(&bad_sensor), 400, "INVALID_ARGUMENT", "exclude_sensors"),
        ("POST", &reweight, south, Some(&without), 404, "NOT_FOUND", &r),
        ("POST", &resolve, south, Some(&resolution), 404, "NOT_FOUND", ""),
        ("POST", &resolve, device, Some(&resolution), 403, "PERMISSION_DENIED", ""),
    ];
    for &(method, path, token, body, status, code, says) in table {
        let m = refused(&w.api(method, path, token, body).await, status, code);
        assert!(
            m.contains(says),
            "{method} {path}: {m:?} does not say {says:?}"
        );
    }
    let garbled = trunkcal_e2e::http(
        w.server.addr,
        "POST",
        &activate,
        &[("Authorization", &format!("Bearer {}", w.north))],
        Some(b"{not json"),
    )
    .await
    .unwrap();
    refused(&garbled, 400, "INVALID_ARGUMENT");
    assert_eq!(
        w.grpc_recipient(&w.drifting.name.clone())
            .await
            .active_calibration_version,
        1,
        "nothing refused changed anything"
    );

    // Activation by the clinician, with its reason: seen over gRPC, in the
    // history's active period and in the audit trail.
    let ok = w.api("POST", &activate, Some(&w.north), Some(&body)).await;
    assert_eq!(ok.status, 200, "{}", ok.text());
    let v = ok.json();
    assert_eq!(v["active"], true, "{v}");
    assert!(
        v["activations"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["actor"].as_str().unwrap().contains("Dr North")
                && a["reason"] == body["reason"]),
        "{v}"
    );
    assert_eq!(
        w.grpc_recipient(&w.drifting.name.clone())
            .await
            .active_calibration_version,
        2
    );
    let history = w
        .api(
            "GET",
            &format!("/api/v1/recipients/{r}/history"),
            Some(&w.north),
            None,
        )
        .await
        .json();
    let v2 = history["entries"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["version"] == 2)
        .expect("version 2 in the history")
        .clone();
    let period = v2["active_periods"].as_array().unwrap().last().unwrap();
    assert_eq!(period["reason"], body["reason"], "{v2}");
    assert!(
        period["actor"].as_str().unwrap().contains("Dr North"),
        "{v2}"
    );
    assert!(period["end_time"].is_null(), "{v2}");
    let m = pb::ListAuditEventsRequest {
        page_size: 500,
        ..Default::default()
    };
    let events =
        w.c.admin
            .list_audit_events(trunkcal_e2e::req(m, Some(&w.admin)))
            .await
            .expect("the audit trail")
            .into_inner()
            .events;
    let audited = events.iter().find(|e| {
        e.action == "activate_calibration" && e.target.ends_with(&format!("{r}/calibrations/2"))
    });
    assert_eq!(
        audited.map(|e| e.detail.as_str()),
        body["reason"].as_str(),
        "{events:?}"
    );

    // Re-weighting: a job, readable by its clinic only.
    let job = w
        .api("POST", &reweight, Some(&w.north), Some(&without))
        .await;
    assert_eq!(job.status, 200, "{}", job.text());
    let job_id = World::id(job.json()["name"].as_str().unwrap()).to_string();
    refused(
        &w.api(
            "GET",
            &format!("/api/v1/jobs/{job_id}"),
            Some(&w.south),
            None,
        )
        .await,
        404,
        "NOT_FOUND",
    );
    let seen = w
        .api(
            "GET",
            &format!("/api/v1/jobs/{job_id}"),
            Some(&w.north),
            None,
        )
        .await;
    assert_eq!(seen.status, 200, "{}", seen.text());
    assert_eq!(seen.json()["cancel_requested"], false, "{}", seen.text());

    // Resolving the request: once only.
    let ok = w
        .api("POST", &resolve, Some(&w.north), Some(&resolution))
        .await;
    assert_eq!(ok.status, 200, "{}", ok.text());
    assert_eq!(ok.json()["state"], "RECALIBRATION_REQUEST_STATE_RESOLVED");
    refused(
        &w.api("POST", &resolve, Some(&w.north), Some(&resolution))
            .await,
        400,
        "FAILED_PRECONDITION",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_its_assets_are_served_with_types_and_etags() {
    let server = trunkcal_e2e::TestServer::setup().auth().start().await;
    let get = |path: &'static str, etag: Option<String>| {
        let addr = server.addr;
        async move {
            let h: Vec<(&str, &str)> = match &etag {
                Some(t) => vec![("If-None-Match", t.as_str())],
                None => vec![],
            };
            trunkcal_e2e::http(addr, "GET", path, &h, None)
                .await
                .unwrap()
        }
    };
    for (path, ty) in [
        ("/", "text/html; charset=utf-8"),
        ("/recipients/abc", "text/html; charset=utf-8"),
        ("/assets/app.js", "text/javascript; charset=utf-8"),
        ("/assets/style.css", "text/css; charset=utf-8"),
        ("/assets/compare.js", "text/javascript; charset=utf-8"),
        ("/assets/svg.js", "text/javascript; charset=utf-8"),
        (
            "/assets/vendor/uPlot.iife.min.js",
            "text/javascript; charset=utf-8",
        ),
    ] {
        let r = get(path, None).await;
        assert_eq!(r.status, 200, "{path}");
        assert_eq!(r.header("content-type"), Some(ty), "{path}");
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{path}"
        );
        assert!(
            r.header("content-security-policy")
                .unwrap()
                .contains("default-src 'self'"),
            "{path}"
        );
        let tag = r.header("etag").expect("an ETag").to_string();
        let again = get(path, Some(tag.clone())).await;
        assert_eq!(again.status, 304, "{path}");
        assert!(again.body.is_empty());
        assert_eq!(
            get(path, Some("\"stale\"".into())).await.status,
            200,
            "{path}"
        );
    }
    assert!(get("/", None).await.text().contains("/assets/app.js"));
    assert_eq!(get("/assets/nope.js", None).await.status, 404);
    server.stop().await;
}

/// `--request-timeout-seconds` bounds a dashboard request as it bounds a
/// gRPC call, and the answer is the API's JSON error, not gRPC trailers: a
/// client that stalls mid-body (declares 200 bytes, sends 10) holds the
/// activation handler past the 1 s limit and gets a 504 naming the
/// setting; the server goes on answering.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_stalled_past_the_timeout_gets_the_json_504() {
    let server = trunkcal_e2e::TestServer::setup()
        .auth()
        .config(|c| c.request_timeout_seconds = 1)
        .start()
        .await;
    let admin = server.admin_token().await;
    let auth = format!("Bearer {admin}");
    let headers = [
        ("Authorization", auth.as_str()),
        ("Content-Type", "application/json"),
    ];
    let r = trunkcal_e2e::http_stalled(
        server.addr,
        "POST",
        "/api/v1/recipients/r1/calibrations/1/activate",
        &headers,
        200,
        br#"{"actor":"#,
    )
    .await
    .expect("the server answers a stalled request");
    let m = refused(&r, 504, "DEADLINE_EXCEEDED");
    assert!(m.starts_with("request_timeout_seconds: "), "{m}");
    let me = trunkcal_e2e::http(
        server.addr,
        "GET",
        "/api/v1/me",
        &[("Authorization", auth.as_str())],
        None,
    )
    .await
    .expect("the server still answers");
    assert_eq!(me.status, 200, "{}", me.text());
    server.stop().await;
}
