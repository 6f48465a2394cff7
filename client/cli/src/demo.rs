//! `trunkcal demo`: the whole service end to end on one simulated person, in
//! one process: a server on an ephemeral port with a temporary database,
//! the recipient, both sessions, both calibrations as background jobs, an
//! activation, the test trials through the live Fuse stream, the paper-style
//! table and the figures.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use indicatif::MultiProgress;
use serde_json::{Value, json};
use trunkcal::remote::{
    FuseResult, NewRecipient, UPLOAD_CHUNK_FRAMES, UploadOptions, fuse_frames_of,
};
use trunkcal::{Client, pb};
use trunkcal_engine::session::{Session, TrialSet};
use trunkcal_engine::simulate::{SimConfig, simulate};
use trunkcal_server::config::Config;
use trunkcal_server::service::Server;

use crate::fusing::{Score, fuse_every_fusion, fusion_label, score_all, score_table};
use crate::labels::{fusion_name, job_state_name, method_name, session_kind_name};
use crate::plot;
use crate::progress;
use crate::render::default_rmse;

#[derive(Clone, Debug)]
pub(crate) struct DemoOptions {
    pub(crate) seed: u64,
    pub(crate) sensors: usize,
    /// `None`: a temporary database, deleted at the end.
    pub(crate) db: Option<PathBuf>,
    /// Where the figures go; `None`: `trunkcal-demo-seed{seed}`.
    pub(crate) out: Option<PathBuf>,
    pub(crate) solver: pb::Solver,
    /// Keep the server up after the run, with authentication on, and print
    /// the dashboard's URL and an admin token (`demo --serve`).
    pub(crate) serve: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            seed: 1,
            sensors: 6,
            db: None,
            out: None,
            solver: pb::Solver::Exact,
            serve: false,
        }
    }
}

/// The rows of `s` whose trial is in `trials`, as a session of their own.
fn select_trials(s: &Session, trials: &TrialSet) -> Result<Session> {
    let frames: Vec<_> = (0..s.len())
        .filter(|&i| trials.contains(s.trial(i)))
        .map(|i| s.raw_frame(i))
        .collect();
    if frames.is_empty() {
        bail!("the session has no frames in trials {trials}");
    }
    Ok(Session::new(s.sensors().to_vec(), frames)?)
}

/// One calibration of the demo, fused on the test trials.
#[derive(Debug)]
struct Fitted {
    label: &'static str,
    calibration: pb::Calibration,
    scores: std::collections::BTreeMap<i32, Score>,
    fused: FuseResult,
}

/// Runs the demo; `say` gets one line per step. Returns a JSON summary.
pub(crate) async fn run_demo(opts: &DemoOptions, say: &mut dyn FnMut(String)) -> Result<Value> {
    let started = Instant::now();
    let steps = 8;
    let step = |k: usize, text: String| format!("[{k}/{steps}] {text}");

    // 1. The server.
    let tmp = tempfile::tempdir().context("temporary directory")?;
    let db = opts
        .db
        .clone()
        .unwrap_or_else(|| tmp.path().join("trunkcal-demo.db"));
    let mut config = Config::for_database(db.clone());
    // To be looked at in a browser, the server asks for tokens, as a real
    // one does: an admin token is made on the database first.
    let admin = if opts.serve {
        config.insecure_local = false;
        Some(admin_token(&db).await?)
    } else {
        None
    };
    let server = Server::build(config)
        .await
        .context("starting the in-process server")?;
    let addr = server.local_addr();
    let shutdown = server.shutdown_token();
    let serving = tokio::spawn(server.run());
    let url = format!("http://{addr}");
    say(step(
        1,
        format!(
            "started an in-process trunkcal server at {url} (database {}{})",
            db.display(),
            if opts.db.is_none() { ", temporary" } else { "" }
        ),
    ));
    let result = demo_body(opts, &url, admin.as_deref(), &step, say).await;
    if let (Some(token), Ok(_)) = (&admin, &result) {
        say(format!(
            "dashboard: {url}/ (sign in with the admin token below; Ctrl-C stops the server)"
        ));
        say(format!("admin token: {token}"));
        tokio::signal::ctrl_c()
            .await
            .context("waiting for Ctrl-C")?;
        say("stopping the server".into());
    }
    shutdown.cancel();
    match tokio::time::timeout(Duration::from_secs(15), serving).await {
        Ok(Ok(Ok(()))) => {}
        Ok(Ok(Err(e))) => eprintln!("warning: server: {e}"),
        Ok(Err(e)) => eprintln!("warning: server task: {e}"),
        Err(_) => eprintln!("warning: the server did not stop within 15 s"),
    }
    let mut summary = result?;
    summary["seconds"] = json!(started.elapsed().as_secs_f64());
    say(format!(
        "demo finished in {:.1} s",
        started.elapsed().as_secs_f64()
    ));
    Ok(summary)
}

/// A new admin token on the database at `db` (created if new), as
/// `trunkcal-server token create --role admin` makes one; its secret.
async fn admin_token(db: &std::path::Path) -> Result<String> {
    use trunkcal_server::auth::{generate_secret, hash_secret};
    use trunkcal_server::store::{NewToken, Store, TokenScope};
    let store = Store::open(db).await.context("opening the demo database")?;
    let secret = generate_secret();
    let token = NewToken {
        scope: TokenScope::Admin,
        label: "demo --serve".into(),
        expires_at: None,
        created_by: "demo".into(),
    };
    store
        .insert_token(token, &hash_secret(&secret))
        .await
        .context("storing the demo's admin token")?;
    store.close().await;
    Ok(secret)
}

async fn demo_body(
    opts: &DemoOptions,
    url: &str,
    token: Option<&str>,
    step: &dyn Fn(usize, String) -> String,
    say: &mut dyn FnMut(String),
) -> Result<Value> {
    let client = Client::connect(url, Duration::from_secs(5)).await?;
    let client = match token {
        Some(t) => client.with_token(Some(&trunkcal::transport::Token::new(t)))?,
        None => client,
    };

    // 2. A simulated person.
    let sim = tokio::task::spawn_blocking({
        let (seed, sensors) = (opts.seed, opts.sensors);
        move || {
            simulate(&SimConfig {
                seed,
                sensors,
                ..SimConfig::default()
            })
        }
    })
    .await??;
    let trials = sim.mocap.trials();
    let train = TrialSet::first_half(&trials);
    let test = TrialSet::second_half(&trials);
    say(step(
        2,
        format!(
            "simulated a recipient (seed {}): {} sensors in random orientations, a {}-trial motion-capture session ({} frames) and a {}-hold goniometer session ({} frames)",
            opts.seed,
            opts.sensors,
            trials.len(),
            sim.mocap.len(),
            sim.truth.goniometer_holds.len(),
            sim.goniometer.len()
        ),
    ));

    // 3. The recipient.
    let sensors: Vec<(String, String)> = sim
        .truth
        .sensors
        .iter()
        .map(|s| {
            let site = serde_json::to_value(s.site)
                .ok()
                .and_then(|v| v.as_str().map(|s| s.replace('_', " ")))
                .unwrap_or_default();
            (s.name.clone(), site)
        })
        .collect();
    let recipient = client
        .create_recipient(NewRecipient {
            external_code: format!(
                "DEMO-{}-{}",
                opts.seed,
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_millis())
            ),
            display_name: format!("Simulated recipient, seed {}", opts.seed),
            sensors,
            notes: "created by trunkcal demo".into(),
            ..Default::default()
        })
        .await?;
    let rname = recipient.name.clone();
    say(step(
        3,
        format!(
            "created {rname} with sensors {}",
            recipient
                .sensors
                .iter()
                .map(|s| format!("{} ({})", s.name, s.site))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    ));

    // 4. Uploads.
    let mut names = Vec::new();
    for (kind, session) in [
        (pb::SessionKind::Mocap, &sim.mocap),
        (pb::SessionKind::Goniometer, &sim.goniometer),
    ] {
        let bar = progress::frames_bar_if_large(session.len(), session_kind_name(kind));
        let s = client
            .upload_session(
                &rname,
                kind,
                session,
                &UploadOptions {
                    notes: format!("simulated, seed {}", opts.seed),
                    ..UploadOptions::default()
                },
                |done, _| bar.set_position(done as u64),
            )
            .await?;
        bar.finish_and_clear();
        names.push(s.name);
    }
    let (mocap_name, gonio_name) = (names[0].clone(), names[1].clone());
    say(step(
        4,
        format!(
            "uploaded both sessions in chunks of {} frames: {mocap_name} (mocap), {gonio_name} (goniometer)",
            UPLOAD_CHUNK_FRAMES
        ),
    ));

    // 5. Both calibrations, as jobs.
    let specs = [
        (
            "mocap",
            pb::CalibrationSpec {
                training_session: mocap_name.clone(),
                training_trials: train.to_string(),
                test_session: mocap_name.clone(),
                test_trials: test.to_string(),
                method: pb::CalibrationMethod::Mocap as i32,
                solver: opts.solver as i32,
                ..Default::default()
            },
        ),
        (
            "goniometer",
            pb::CalibrationSpec {
                training_session: gonio_name.clone(),
                test_session: mocap_name.clone(),
                test_trials: test.to_string(),
                method: pb::CalibrationMethod::Goniometer as i32,
                solver: opts.solver as i32,
                ..Default::default()
            },
        ),
    ];
    say(step(
        5,
        format!(
            "queued two calibration jobs: motion capture on trials {train}, and goniometer on its holds; both tested on mocap trials {test}"
        ),
    ));
    let multi = MultiProgress::new();
    let mut watches = Vec::new();
    for (label, spec) in specs {
        let job = client.start_calibration(&rname, spec).await?;
        let bar = progress::job_bar(Some(&multi), label);
        let client = client.clone();
        watches.push(tokio::spawn(async move {
            let done = client
                .watch_job(&job.name, |j| progress::show_job(&bar, j))
                .await;
            bar.finish_and_clear();
            done.map(|j| (label, j))
        }));
    }
    let mut calibrations = Vec::new();
    for w in watches {
        let (label, job) = w.await??;
        if job.state() != pb::JobState::Succeeded {
            bail!(
                "the {label} calibration {} ended {}: {}",
                job.name,
                job_state_name(job.state()),
                job.error
            );
        }
        let cal = client.get_calibration(&job.calibration).await?;
        say(format!(
            "      {label}: {} by {} ({})",
            cal.name,
            job.name,
            match cal.test_metrics.as_ref().and_then(default_rmse) {
                Some((p, r)) => format!(
                    "test RMSE {p:.2}° pitch, {r:.2}° roll with the {} fusion",
                    fusion_name(cal.default_fusion())
                ),
                None => "no test metrics".into(),
            }
        ));
        calibrations.push((label, cal));
    }

    // 6. Activate the one that tested better.
    let mean_rmse = |c: &pb::Calibration| {
        c.test_metrics
            .as_ref()
            .and_then(default_rmse)
            .map_or(f64::INFINITY, |(p, r)| (p + r) / 2.0)
    };
    let best = calibrations
        .iter()
        .min_by(|a, b| mean_rmse(&a.1).total_cmp(&mean_rmse(&b.1)))
        .expect("two calibrations");
    let active = client
        .activate_calibration(&best.1.name, "trunkcal demo")
        .await?;
    say(step(
        6,
        format!(
            "activated {} ({} calibration: the lower mean test RMSE, {:.2}°)",
            active.name,
            best.0,
            mean_rmse(&best.1)
        ),
    ));

    // 7. The test trials through the live Fuse stream, once per version.
    let test_session = select_trials(&sim.mocap, &test)?;
    let frames = fuse_frames_of(&test_session);
    let mut fitted = Vec::new();
    for (label, cal) in &calibrations {
        let fused = fuse_every_fusion(&client, &rname, cal.version, &frames, label).await?;
        let scores = score_all(&test_session, &fused.frames, |_| true);
        fitted.push(Fitted {
            label,
            calibration: cal.clone(),
            scores,
            fused,
        });
    }
    say(step(
        7,
        format!(
            "fused the {} frames of test trials {test} through the Fuse stream with each version (every fusion returned):",
            frames.len()
        ),
    ));
    let mut json_tables = serde_json::Map::new();
    for f in &fitted {
        let title = match f.label {
            "mocap" => format!(
                "Table 2 style: motion-capture calibration {} (train trials {train}, test trials {test})",
                f.calibration.name
            ),
            _ => format!(
                "Table 3 style: clinical (goniometer) calibration {} (test: mocap trials {test})",
                f.calibration.name
            ),
        };
        let rows: Vec<(String, &Score)> = f
            .scores
            .iter()
            .map(|(k, s)| (fusion_label(*k, f.calibration.default_fusion), s))
            .collect();
        say(String::new());
        say(title);
        for line in score_table(&rows).lines() {
            say(line.to_string());
        }
        let mut t = serde_json::Map::new();
        for (k, s) in &f.scores {
            let name = fusion_name(pb::Fusion::try_from(*k).unwrap_or_default());
            if let Some(m) = &s.metrics {
                t.insert(name.into(), serde_json::to_value(m)?);
            }
        }
        json_tables.insert(
            f.label.into(),
            json!({
                "calibration": f.calibration.name,
                "method": method_name(f.calibration.spec.clone().unwrap_or_default().method()),
                "default_fusion": fusion_name(f.calibration.default_fusion()),
                "fusion": t,
            }),
        );
    }
    say(String::new());

    // 8. Figures for the active version on the first test trial.
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("trunkcal-demo-seed{}", opts.seed)));
    let shown = fitted
        .iter()
        .find(|f| f.calibration.name == active.name)
        .expect("the active calibration was fused");
    let first_test = test.as_slice()[0];
    let rows: Vec<usize> = (0..test_session.len())
        .filter(|&i| test_session.trial(i) == first_test)
        .collect();
    let figs = plot::figures(
        format!(
            "{} — trial {first_test}, {} v{}",
            crate::render::recipient_label(&recipient),
            shown.label,
            shown.calibration.version
        ),
        &test_session,
        &shown.fused.frames,
        &rows,
        &shown.fused.opened,
        &shown.calibration.document_json,
    )?;
    let files = tokio::task::spawn_blocking({
        let out = out.clone();
        move || plot::write_figures(&out, &figs)
    })
    .await??;
    say(step(
        8,
        format!(
            "wrote {} figures (pitch and roll vs reference for test trial {first_test}, fusion weights; PNG and SVG) to {}",
            files.len(),
            out.display()
        ),
    ));
    Ok(json!({
        "server": url,
        "recipient": rname,
        "sessions": {"mocap": mocap_name, "goniometer": gonio_name},
        "active": active.name,
        "tables": json_tables,
        "figures_dir": out.display().to_string(),
        "figures": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    }))
}
