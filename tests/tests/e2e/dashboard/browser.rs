//! The dashboard in headless Chromium and Firefox against a real server
//! holding a simulated 90-day recipient and a second clinic. Firefox (first,
//! since it only reads): a wrong token refused, the recipients table scoped
//! to the clinic, the drifted module flagged with its chart. Chromium:
//! sign-in (a wrong token
//! and a device token refused), the recipients table scoped to the clinic,
//! the drifted module flagged on the recipient's page with its chart,
//! re-weighting, activation (seen over gRPC), resolving the request and a
//! review through the page, and the other clinic's
//! clinician told "not found" at the same URL. Screenshots of each page go
//! to `$TRUNKCAL_SCREENSHOTS`, or `dashboard-screenshots` in Cargo's
//! temporary directory for integration tests; the path is printed
//! (Firefox's are named `firefox-*.png`).

use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use trunkcal_e2e::{Browser, Firefox};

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

/// What the flows need of a browser, the same in Chromium ([`Browser`],
/// WebDriver through chromedriver) and Firefox ([`Firefox`], its built-in
/// WebDriver BiDi).
trait Page {
    async fn eval(&self, script: &str, args: Vec<Value>) -> Value;
    async fn wait_for(&self, css: &str);
    async fn type_into(&self, css: &str, text: &str);
    async fn click(&self, css: &str);
}

macro_rules! page {
    ($t:ty) => {
        impl Page for $t {
            async fn eval(&self, script: &str, args: Vec<Value>) -> Value {
                <$t>::eval(self, script, args).await
            }
            async fn wait_for(&self, css: &str) {
                <$t>::wait_for(self, css).await;
            }
            async fn type_into(&self, css: &str, text: &str) {
                <$t>::type_into(self, css, text).await
            }
            async fn click(&self, css: &str) {
                <$t>::click(self, css).await
            }
        }
    };
}
page!(Browser);
page!(Firefox);

async fn sign_in(b: &impl Page, token: &str, name: &str) {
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

async fn count(b: &impl Page, css: &str) -> u64 {
    b.eval(
        "return document.querySelectorAll(arguments[0]).length;",
        vec![json!(css)],
    )
    .await
    .as_u64()
    .unwrap_or(0)
}

/// Where the focus is after a key: its place among the page's focusable
/// elements in document (reading) order, whether the browser shows it as
/// keyboard focus with an outline, and whether it is `arguments[0]`.
const FOCUS: &str = "const all = [...document.querySelectorAll('a[href], button, input, select, textarea, [tabindex]')]
    .filter((e) => e.tabIndex >= 0 && !e.disabled && e.getClientRects().length);
  const a = document.activeElement;
  return { index: all.indexOf(a), what: a.outerHTML.slice(0, 80),
    visible: a.matches(':focus-visible') && getComputedStyle(a).outlineStyle !== 'none',
    target: a === document.querySelector(arguments[0]) };";

/// Tabs from the top of the page until `target` has the focus, checking at
/// each stop that the focus moved forward in reading order and is visible.
async fn tab_to(b: &Browser, target: &str) {
    b.eval(
        "document.activeElement.blur(); window.scrollTo(0, 0); return true;",
        vec![],
    )
    .await;
    let mut last = -1;
    for stop in 1..=40 {
        b.press(Browser::TAB).await;
        let v = b.eval(FOCUS, vec![json!(target)]).await;
        let index = v["index"].as_i64().unwrap_or(-1);
        assert!(index > last, "Tab stop {stop} did not move forward: {v}");
        assert_eq!(
            v["visible"], true,
            "Tab stop {stop} is not visibly focused: {v}"
        );
        last = index;
        if v["target"] == true {
            return;
        }
    }
    panic!("{target} not reached in 40 Tab stops");
}

/// Every badge says its state in words (a symbol and colour besides).
async fn badges_have_words(b: &impl Page) {
    let silent = b
        .eval(
            "return [...document.querySelectorAll('.badge')].map((e) => e.textContent.trim())
               .filter((t) => !/[a-z]{3,}/i.test(t));",
            vec![],
        )
        .await;
    assert_eq!(silent, json!([]), "badges without words");
}

/// The chart's points, as the page counts them.
async fn chart_points(b: &impl Page) -> u64 {
    b.eval(
        "return Number(document.getElementById('drift-chart').dataset.points);",
        vec![],
    )
    .await
    .as_u64()
    .unwrap_or(0)
}

/// The main flow in Firefox, reading only (the world is Chromium's next):
/// a wrong token refused, the clinic's recipients only, the drifted module
/// flagged on the recipient's page and its chart drawn with points.
async fn in_firefox(w: &World, dir: &Path) {
    let f = Firefox::start().await;
    let base = w.server.url();
    f.goto(&format!("{base}/")).await;
    sign_in(&f, "tcal_not-a-real-token", "Dr North").await;
    let m = f.text("#signin-message [role=alert]").await;
    assert!(
        m.contains("Sign-in failed") && m.contains("unknown token"),
        "{m}"
    );
    f.screenshot(&dir.join("firefox-signin.png")).await;

    sign_in(&f, &w.north, "Dr North").await;
    f.wait_for("#recipients tbody tr").await;
    assert_eq!(count(&f, "#recipients tbody tr").await, 2);
    let table = f.text("#recipients").await;
    assert!(
        table.contains("N-0001") && table.contains("N-0002") && !table.contains("S-0001"),
        "{table}"
    );
    let row = format!("#recipients tr[data-recipient='{}']", w.drifting.name);
    assert!(
        f.text(&format!("{row} .flag"))
            .await
            .contains("recalibrate")
    );
    badges_have_words(&f).await;
    f.screenshot(&dir.join("firefox-recipients.png")).await;

    f.click(&format!("{row} th a")).await;
    f.wait_for("#drift-chart canvas").await;
    let badge = format!(
        "#drift-badges [data-sensor='{}'][data-state='DRIFT_STATE_DRIFTED']",
        w.jumped
    );
    assert_eq!(count(&f, &badge).await, 1, "the jumped module flagged");
    let points = chart_points(&f).await;
    assert!(points >= 6 * 30, "the chart has {points} points");
    assert!(
        f.text("#advice")
            .await
            .contains("Recalibration recommended")
    );
    f.set_window(1280, 2400).await;
    f.eval("window.scrollTo(0, 0); return true;", vec![]).await;
    f.screenshot(&dir.join("firefox-recipient.png")).await;
    f.quit().await;
}

/// One world for both browsers: building the 90-day recipient is most of
/// the test's time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clinician_follows_a_drifting_recipient_and_activates_a_version() {
    let mut w = World::build(90).await;
    let dir = shots();
    in_firefox(&w, &dir).await;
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
    badges_have_words(&b).await;
    b.screenshot(&dir.join("recipients.png")).await;

    // By keyboard: Tab to the drifting recipient's link, Enter opens its
    // page, where the module is flagged and the chart drawn with its points.
    let link = format!("{row} th a");
    tab_to(&b, &link).await;
    b.press(Browser::ENTER).await;
    b.wait_for("#drift-chart canvas").await;
    badges_have_words(&b).await;
    let badge = format!(
        "#drift-badges [data-sensor='{}'][data-state='DRIFT_STATE_DRIFTED']",
        w.jumped
    );
    assert_eq!(
        count(&b, &badge).await,
        1,
        "the jumped module flagged on the page"
    );
    let points = chart_points(&b).await;
    // Six sensors, one point per wear day that had still windows.
    assert!(points >= 6 * 30, "the chart has {points} points");
    let advice = b.text("#advice").await;
    assert!(
        advice.contains("Recalibration recommended") && advice.contains(&w.jumped),
        "{advice}"
    );
    assert_eq!(count(&b, "#timeline li").await, 2);
    // Exports: the history as CSV and the chart as PNG and SVG, caught
    // where the page hands them to the browser's download.
    b.eval(
        "window.__exports = []; const make = URL.createObjectURL; \
         URL.createObjectURL = (blob) => { window.__exports.push(blob); return make(blob); };",
        vec![],
    )
    .await;
    b.click("#export-history").await;
    b.click("#export-chart").await;
    b.click("#export-chart-svg").await;
    let exported = trunkcal_e2e::wait_until(std::time::Duration::from_secs(10), "the three exports", async || {
        let v = b
            .eval(
                // WebDriver waits for a returned promise.
                "return window.__exports.length < 3 ? null : \
                 Promise.all(window.__exports.map(async (x) => ({type: x.type, size: x.size, text: x.type === 'image/png' ? '' : await x.text()})));",
                vec![],
            )
            .await;
        if v.is_array() { Ok(v) } else { Err(v) }
    })
    .await;
    assert_eq!(exported[0]["type"], "text/csv", "{exported}");
    assert!(
        exported[0]["text"]
            .as_str()
            .unwrap()
            .starts_with("\"version\",\"made\""),
        "{exported}"
    );
    assert_eq!(exported[1]["type"], "image/png", "{exported}");
    assert!(exported[1]["size"].as_u64().unwrap() > 5_000, "{exported}");
    // The SVG is drawn, not a picture inside one: a line per sensor through
    // its points, and the axes' labels as text.
    assert_eq!(exported[2]["type"], "image/svg+xml");
    let svg = exported[2]["text"].as_str().unwrap();
    assert!(
        svg.starts_with("<svg") && !svg.contains("<image"),
        "{}",
        &svg[..200.min(svg.len())]
    );
    assert_eq!(svg.matches("<polyline").count(), 6, "one line per sensor");
    assert!(svg.matches("<circle").count() >= 6 * 30, "a mark per point");
    std::fs::write(dir.join("drift.svg"), svg).expect("the exported SVG written");
    for label in [
        "recording date (UTC)",
        "median disagreement (degrees)",
        &w.jumped,
    ] {
        assert!(svg.contains(label), "the SVG lacks {label:?}");
    }

    // Compare the active version with the re-weighted one: rotation change
    // per sensor and both scored on the same data.
    b.click("#compare-run").await;
    b.wait_for("#compare-sensors").await;
    assert_eq!(count(&b, "#compare-sensors tbody tr").await, 6);
    let cross = b.text("#compare-cross").await;
    assert!(
        cross.contains("Version 1") && cross.contains("Version 2"),
        "{cross}"
    );
    let moved = b
        .text(&format!("#compare-sensors tr[data-sensor='{}']", w.jumped))
        .await;
    assert!(moved.contains("left out of v2"), "{moved}");
    b.eval(
        "document.getElementById('compare').scrollIntoView(); return true;",
        vec![],
    )
    .await;
    b.screenshot(&dir.join("compare.png")).await;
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
    let why = format!("{} moved; re-weighted until the lab visit", w.jumped);
    b.type_into("#confirm-text", &why).await;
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
        history.contains("activated by")
            && history.contains("Dr North")
            && history.contains(&format!(": {why}")),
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

    // A follow-up goniometer fit (version 4) leaned on the lab's version 1
    // for the modules that stayed, and the timeline says so in words.
    let v4 = w.follow_up_goniometer().await;
    assert!(v4.ends_with("/calibrations/4"), "{v4}");

    // On a tablet (768 px wide): the page reflows, nothing wider than the
    // screen but the tables that scroll in their own box.
    b.set_window(768, 2000).await;
    b.goto(&format!("{base}/recipients/{r}")).await;
    b.wait_for("#drift-chart canvas").await;
    b.wait_for("#timeline li[data-version='4']").await;
    let v4 = b.text("#timeline li[data-version='4']").await;
    assert!(
        v4.contains("fit (goniometer, exact solver); leaned on v1 (")
            && v4.contains(&format!("{} moved ", w.jumped))
            && v4.contains(", fitted alone)"),
        "{v4}"
    );
    let overflow = b
        .eval(
            "return document.documentElement.scrollWidth - document.documentElement.clientWidth;",
            vec![],
        )
        .await;
    assert_eq!(overflow, json!(0), "the page scrolls sideways at 768 px");
    b.eval("window.scrollTo(0, 0); return true;", vec![]).await;
    b.screenshot(&dir.join("recipient-tablet.png")).await;
    b.set_window(1280, 1000).await;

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
