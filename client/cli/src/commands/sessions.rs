//! `trunkcal sessions …`.

use std::path::PathBuf;
use std::time::SystemTime;

use anyhow::Result;
use clap::{Subcommand, ValueEnum};
use serde_json::{Value, json};
use trunkcal::csv::{read_session_path, write_session_path};
use trunkcal::names::session_name;
use trunkcal::remote::UploadOptions;
use trunkcal::{Client, pb};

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
    Upload {
        file: PathBuf,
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
    /// Write a stored session as Session CSV v1.
    Export {
        name: String,
        #[arg(long)]
        recipient: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
}

pub(crate) async fn run(client: &Client, out: Output, c: SessionsCommand) -> Result<()> {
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
            let (meta, session) = client.export_session(&name).await?;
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
