//! `trunkcal jobs …`.

use anyhow::Result;
use clap::Subcommand;
use serde_json::Value;
use trunkcal::names::job_name;
use trunkcal::{Client, pb};

use crate::output::{Output, print_json};
use crate::render;

#[derive(Subcommand, Debug)]
pub(crate) enum JobsCommand {
    List {
        #[arg(long)]
        recipient: Option<String>,
    },
    Show {
        name: String,
    },
    /// Cancels a queued or running job and waits until it is done: a
    /// running fit stops when its worker next reports progress, so the job
    /// printed is `cancelled` (or `succeeded`, if it finished first).
    Cancel {
        name: String,
        /// Return at once with the job as it is now (a running job is then
        /// still `running`, shown as `running, cancelling`, and
        /// `"cancel_requested": true` in --json).
        #[arg(long)]
        no_wait: bool,
    },
}

pub(crate) async fn run(client: &Client, out: Output, c: JobsCommand) -> Result<()> {
    let one = |j: &pb::Job| -> Result<()> {
        if out.json {
            print_json(&render::job_json(j))
        } else {
            print!("{}", render::job_text(j));
            Ok(())
        }
    };
    match c {
        JobsCommand::List { mut recipient } => {
            super::recipients::resolve_in_place(client, recipient.as_mut()).await?;
            let js = client.list_jobs(recipient.as_deref()).await?;
            if out.json {
                print_json(&Value::Array(js.iter().map(render::job_json).collect()))?;
            } else {
                // Codes are a convenience: a caller who may list jobs but
                // not recipients sees the names.
                let codes = client
                    .list_recipients()
                    .await
                    .unwrap_or_default()
                    .into_iter()
                    .map(|r| (r.name, r.external_code))
                    .collect();
                print!("{}", render::jobs_table(&js, &codes));
            }
        }
        JobsCommand::Show { name } => one(&client.get_job(&job_name(&name)).await?)?,
        JobsCommand::Cancel { name, no_wait } => {
            let name = job_name(&name);
            let job = client.cancel_job(&name).await?;
            if job.done || no_wait {
                one(&job)?
            } else {
                one(&client.watch_job(&name, |_| {}).await?)?
            }
        }
    }
    Ok(())
}
