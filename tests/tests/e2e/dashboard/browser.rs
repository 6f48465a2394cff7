//! The dashboard in headless Chromium against a real server holding a
//! simulated 90-day recipient and a second clinic: sign-in (a wrong token
//! and a device token refused), the recipients table scoped to the clinic,
//! the drifted module flagged on the recipient's page with its chart,
//! re-weighting, activation (seen over gRPC), resolving the request and a
//! review through the page, and the other clinic's
//! clinician told "not found" at the same URL. Screenshots of each page go
//! to `$TRUNKCAL_SCREENSHOTS`, or `dashboard-screenshots` in Cargo's
//! temporary directory for integration tests; the path is printed.

use std::path::PathBuf;

use serde_json::json;
use trunkcal_e2e::Browser;

use super::World;

fn shots() -> PathBuf {
    let dir = std::env::var_os("TRUNKCAL_SCREENSHOTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard-screenshots")
        });
    std::fs::create_dir_all(&dir).expect("the screenshot folder");
    eprintln!("dashboard screenshots: {}", dir.display());
    dir
}

async fn sign_in(b: &Browser, token: &str, name: &str) {
    b.wait_for("#signin").await;
    // A fresh form: no earlier value, no earlier message to mistake for this one's.
    b.eval(
        "document.getElementById('token').value = ''; \
         document.getElementById('your-name').value = ''; \
         document.getElementById('signin-message').replaceChildren();",
        vec![],
    )
    .await;
    b.type_into("#token", token).await;
    b.type_into("#your-name", name).await;
    b.click("#signin-button").await;
}

async fn count(b: &Browser, css: &str) -> u64 {
    b.eval(
        "return document.querySelectorAll(arguments[0]).length;",
        vec![json!(css)],
    )
    .await
    .as_u64()
    .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clinician_follows_a_drifting_recipient_and_activates_a_version() {
    let mut w = World::build(90).await;
    let dir = shots();
    let b = Browser::start().await;
    let base = w.server.url();
    let r = World::id(&w.drifting.name).to_string();

    // A wrong token, then a device token: refused, the form stays.
    b.goto(&format!("{base}/")).await;
    sign_in(&b, "tcal_not-a-real-token", "Dr North").await;
    let m = b.text("#signin-message [role=alert]").await;
    assert!(
        m.contains("Sign-in failed") && m.contains("unknown token"),
        "{m}"
    );
    b.screenshot(&dir.join("signin.png")).await;
    sign_in(&b, &w.device, "phone").await;
    b.wait_for("#signin-message [role=alert]").await;
    let m = b.text("#signin-message [role=alert]").await;
    assert!(m.contains("device token"), "{m}");

    // The clinician: the table lists this clinic's recipients only, and
    // the drifting one stands out (a flag in words, not only colour).
    sign_in(&b, &w.north, "Dr North").await;
    b.wait_for("#recipients tbody tr").await;
    assert_eq!(count(&b, "#recipients tbody tr").await, 2);
    let table = b.text("#recipients").await;
    assert!(
        table.contains("N-0001") && table.contains("N-0002"),
        "{table}"
    );
    assert!(
        !table.contains("S-0001"),
        "another clinic's recipient listed: {table}"
    );
    let row = format!("#recipients tr[data-recipient='{}']", w.drifting.name);
    let flagged = b.text(&format!("{row} .flag")).await;
    assert!(flagged.contains("recalibrate"), "{flagged}");
    assert_eq!(count(&b, &format!("{row}.attention")).await, 1);
    let badge = format!(
        "{row} [data-sensor='{}'][data-state='DRIFT_STATE_DRIFTED']",
        w.jumped
    );
    assert_eq!(
        count(&b, &badge).await,
        1,
        "the jumped module's badge in the table"
    );
    b.screenshot(&dir.join("recipients.png")).await;

    // The recipient's page: the module flagged, the chart drawn with its points.
    b.click(&format!("{row} th a")).await;
    b.wait_for("#drift-chart canvas").await;
    let badge = format!(
        "#drift-badges [data-sensor='{}'][data-state='DRIFT_STATE_DRIFTED']",
        w.jumped
    );
    assert_eq!(
        count(&b, &badge).await,
        1,
        "the jumped module flagged on the page"
    );
    let points: u64 = b
        .eval(
            "return Number(document.getElementById('drift-chart').dataset.points);",
            vec![],
        )
        .await
        .as_u64()
        .unwrap_or(0);
    // Six sensors, one point per wear day that had still windows.
    assert!(points >= 6 * 30, "the chart has {points} points");
    let advice = b.text("#advice").await;
    assert!(
        advice.contains("Recalibration recommended") && advice.contains(&w.jumped),
        "{advice}"
    );
    assert_eq!(count(&b, "#timeline li").await, 2);
    // Exports: the history as CSV and the chart as PNG, caught where the
    // page hands them to the browser's download.
    b.eval(
        "window.__exports = []; const make = URL.createObjectURL; \
         URL.createObjectURL = (blob) => { window.__exports.push(blob); return make(blob); };",
        vec![],
    )
    .await;
    b.click("#export-history").await;
    b.click("#export-chart").await;
    let exported = trunkcal_e2e::wait_until(std::time::Duration::from_secs(10), "both exports", async || {
        let v = b
            .eval(
                // WebDriver waits for a returned promise.
                "return window.__exports.length < 2 ? null : \
                 Promise.all(window.__exports.map(async (x) => ({type: x.type, size: x.size, head: (await x.text()).slice(0, 40)})));",
                vec![],
            )
            .await;
        if v.is_array() { Ok(v) } else { Err(v) }
    })
    .await;
    assert_eq!(exported[0]["type"], "text/csv", "{exported}");
    assert!(
        exported[0]["head"]
            .as_str()
            .unwrap()
            .starts_with("\"version\",\"made\""),
        "{exported}"
    );
    assert_eq!(exported[1]["type"], "image/png", "{exported}");
    assert!(exported[1]["size"].as_u64().unwrap() > 5_000, "{exported}");
    b.set_window(1280, 2400).await;
    // The export clicks scrolled the page; the screenshot shows it from its top.
    b.eval("window.scrollTo(0, 0); return true;", vec![]).await;
    b.screenshot(&dir.join("recipient.png")).await;
    b.set_window(1280, 1000).await;

    // Re-weight the active version without the drifted modules: a third
    // version, made by a job the page follows, not activated.
    let clear = "document.getElementById('action-result').replaceChildren();";
    b.eval(clear, vec![]).await;
    b.click("#reweight").await;
    b.wait_for("dialog#confirm[open]").await;
    b.click("#confirm-ok").await;
    b.wait_for("#timeline li[data-version='3']").await;
    let made = b.text("#action-result [role=status]").await;
    assert!(made.contains("Version 3 made"), "{made}");
    let v3 = b.text("#timeline li[data-version='3']").await;
    assert!(
        v3.contains("re-weighted from v1 without") && v3.contains(&w.jumped),
        "{v3}"
    );

    // Activate version 2 through the page, confirming in the dialog.
    b.eval(clear, vec![]).await;
    b.click("button.activate[data-version='2']").await;
    b.wait_for("dialog#confirm[open]").await;
    b.type_into("#confirm-text", "Dr North, re-weighted until the lab visit")
        .await;
    b.screenshot(&dir.join("activate.png")).await;
    b.click("#confirm-ok").await;
    let done = b.text("#action-result [role=status]").await;
    assert!(done.contains("Version 2 is now active"), "{done}");
    assert_eq!(
        w.grpc_recipient(&w.drifting.name.clone())
            .await
            .active_calibration_version,
        2,
        "GetRecipient reports the version activated through the page"
    );
    let history = b.text("#timeline li[data-version='2']").await;
    assert!(
        history.contains("active") && history.contains("Dr North"),
        "{history}"
    );

    // Resolve the phone's request, saying what was done.
    b.eval(clear, vec![]).await;
    b.click("#requests button.resolve").await;
    b.wait_for("dialog#confirm[open]").await;
    b.type_into("#confirm-text", "re-weighted until the lab visit")
        .await;
    b.click("#confirm-ok").await;
    let done = b.text("#action-result [role=status]").await;
    assert!(done.contains("Request resolved"), "{done}");
    let requests = b.text("#requests").await;
    assert!(
        requests.contains("resolved by") && requests.contains("re-weighted until the lab visit"),
        "{requests}"
    );
    assert_eq!(count(&b, "#requests button.resolve").await, 0);

    // Review the old version against the one now active.
    b.click("button.review[data-version='1']").await;
    let review = b.text("#review-1 [role=status]").await;
    assert!(
        review.contains("Review of version 1 against the active one"),
        "{review}"
    );

    // The other clinic's clinician, at the same URL: not found.
    b.eval("sessionStorage.clear();", vec![]).await;
    b.goto(&format!("{base}/recipients/{r}")).await;
    sign_in(&b, &w.south, "Dr South").await;
    let m = b.text("#page-error [role=alert]").await;
    assert!(m.contains("not found"), "{m}");
    assert!(!b.text("main").await.contains("N-0001"));
    b.screenshot(&dir.join("not-found.png")).await;
    b.quit().await;
    w.server.stop().await;
}
