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
    Cancel {
        name: String,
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
        JobsCommand::Cancel { name } => one(&client.cancel_job(&job_name(&name)).await?)?,
    }
    Ok(())
}
