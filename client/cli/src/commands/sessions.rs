//! `trunkcal sessions …`.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{Result, bail};
use clap::{Subcommand, ValueEnum};
use serde_json::{Value, json};
use trunkcal::csv::{SessionFile, read_session_path, write_session_path};
use trunkcal::names::session_name;
use trunkcal::remote::UploadOptions;
use trunkcal::{Client, pb};

use super::recipients::resolve_recipient;
use crate::output::{Output, print_json};
use crate::progress;
use crate::render;

#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum KindArg {
    Mocap,
    Goniometer,
    Wear,
}

impl KindArg {
    fn pb(self) -> pb::SessionKind {
        match self {
            KindArg::Mocap => pb::SessionKind::Mocap,
            KindArg::Goniometer => pb::SessionKind::Goniometer,
            KindArg::Wear => pb::SessionKind::Wear,
        }
    }
}

#[derive(Subcommand, Debug)]
pub(crate) enum SessionsCommand {
    /// Upload a Session CSV v1 file; prints the new session's name.
    /// Refused before anything is sent: a mocap or goniometer file without
    /// a single reference row, a --kind that contradicts the file's
    /// `# kind:` comment.
    Upload {
        file: PathBuf,
        /// The recipient: code (SCI-003), ID or recipients/ID.
        #[arg(long)]
        recipient: String,
        #[arg(long, value_enum)]
        kind: KindArg,
        #[arg(long, default_value = "")]
        notes: String,
        /// Hz (default: from the frame times).
        #[arg(long)]
        sample_rate: Option<f64>,
        /// When the recording started, RFC 3339 in UTC, e.g.
        /// 2026-03-01T08:00:00Z (default: the server's now). The drift
        /// monitor counts wear recorded after a version was made.
        #[arg(long, value_name = "RFC3339", value_parser = humantime::parse_rfc3339_weak)]
        recorded_at: Option<SystemTime>,
    },
    List {
        #[arg(long)]
        recipient: String,
        #[arg(long, value_enum)]
        kind: Option<KindArg>,
    },
    /// One session (full name, or ID with --recipient).
    Show {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
    },
    /// Write a stored session as Session CSV v1. What round-trips, bit for
    /// bit: sensor names and order, every frame's t, trial, label,
    /// ref_pitch/ref_roll and readings (a dropout stays empty). Not stored,
    /// so not written: the uploaded file's comment lines and its
    /// C7/SACR/LASI/RASI marker columns (the references derived from them
    /// are the ref_pitch/ref_roll written).
    Export {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
}

/// What can be known wrong about an upload from its file alone, as an
/// error naming the file (and the comment's line), before it is sent.
fn check_upload(path: &Path, f: &SessionFile, kind: KindArg) -> Result<()> {
    let kind_name = kind
        .pb()
        .as_str_name()
        .trim_start_matches("SESSION_KIND_")
        .to_lowercase();
    if let Some(said) = kind_comment(&f.comments) {
        if said != kind_name {
            let line = kind_comment_line(path).map_or(String::new(), |l| format!("line {l}: "));
            bail!(
                "{}: {line}`# kind: {said}` contradicts --kind {kind_name}; \
                 give --kind {said} or fix the comment",
                path.display()
            );
        }
    }
    let session = &f.session;
    let references = (0..session.len())
        .filter(|&i| session.reference(i).is_some())
        .count();
    if references == 0 && !matches!(kind, KindArg::Wear) {
        bail!(
            "{}: --kind {kind_name} but no row has a reference (ref_pitch/ref_roll, or C7 and SACR \
             markers); a recording without references is --kind wear",
            path.display()
        );
    }
    Ok(())
}

/// The kind a file's `# kind: K` comment states, if it has one.
fn kind_comment(comments: &[String]) -> Option<String> {
    comments
        .iter()
        .find_map(|c| Some(c.trim().strip_prefix("kind:")?.trim().to_lowercase()))
}

/// The physical line of that comment, among the lines before the header.
fn kind_comment_line(path: &Path) -> Option<usize> {
    use std::io::BufRead as _;
    let file = std::io::BufReader::new(std::fs::File::open(path).ok()?);
    for (i, line) in file.lines().enumerate() {
        let line = line.ok()?;
        let t = line.trim_start();
        if !t.starts_with('#') && !t.is_empty() {
            return None;
        }
        if t.trim_start_matches('#').trim().starts_with("kind:") {
            return Some(i + 1);
        }
    }
    None
}

impl SessionsCommand {
    /// The `--recipient` given, to resolve a code in.
    fn recipient_mut(&mut self) -> Option<&mut String> {
        match self {
            Self::List { recipient, .. } => Some(recipient),
            Self::Show { recipient, .. } | Self::Export { recipient, .. } => recipient.as_mut(),
            // Resolved after the file is checked, so a bad file fails first.
            Self::Upload { .. } => None,
        }
    }
}

pub(crate) async fn run(client: &Client, out: Output, mut c: SessionsCommand) -> Result<()> {
    super::recipients::resolve_in_place(client, c.recipient_mut()).await?;
    match c {
        SessionsCommand::Upload {
            file,
            recipient,
            kind,
            notes,
            sample_rate,
            recorded_at,
        } => {
            let f = read_session_path(&file)?;
            check_upload(&file, &f, kind)?;
            let recipient = resolve_recipient(client, &recipient).await?;
            let bar = progress::frames_bar_if_large(f.session.len(), "uploading");
            let s = client
                .upload_session(
                    &recipient,
                    kind.pb(),
                    &f,
                    &UploadOptions {
                        notes,
                        sample_rate_hz: sample_rate,
                        recorded_at: recorded_at.map(prost_types::Timestamp::from),
                        ..UploadOptions::default()
                    },
                    |done, _| bar.set_position(done as u64),
                )
                .await?;
            bar.finish_and_clear();
            if out.json {
                print_json(&render::session_json(&s))?;
            } else {
                println!("{}", s.name);
            }
        }
        SessionsCommand::List { recipient, kind } => {
            let ss = client
                .list_sessions(
                    &recipient,
                    kind.map_or(pb::SessionKind::Unspecified, KindArg::pb),
                )
                .await?;
            if out.json {
                print_json(&Value::Array(ss.iter().map(render::session_json).collect()))?;
            } else {
                print!("{}", render::sessions_table(&ss));
            }
        }
        SessionsCommand::Show { name, recipient } => {
            let s = client
                .get_session(&session_name(&name, recipient.as_deref())?)
                .await?;
            if out.json {
                print_json(&render::session_json(&s))?;
            } else {
                print!("{}", render::session_text(&s));
            }
        }
        SessionsCommand::Export {
            name,
            recipient,
            out: path,
        } => {
            let name = session_name(&name, recipient.as_deref())?;
            let mut bar = None;
            let (meta, session) = client
                .export_session_with_progress(&name, |done, total| {
                    bar.get_or_insert_with(|| progress::frames_bar_if_large(total, "exporting"))
                        .set_position(done as u64);
                })
                .await?;
            if let Some(bar) = bar {
                bar.finish_and_clear();
            }
            write_session_path(&path, &session, None, &[])?;
            if out.json {
                print_json(&json!({
                    "session": meta.name,
                    "frames": session.len(),
                    "out": path.display().to_string(),
                }))?;
            } else {
                println!(
                    "wrote {} ({} frames of {})",
                    path.display(),
                    session.len(),
                    meta.name
                );
            }
        }
    }
    Ok(())
}
