//! `trunkcal recipients …`.

use anyhow::{Result, bail};
use clap::Subcommand;
use serde_json::Value;
use trunkcal::Client;
use trunkcal::remote::NewRecipient;

use crate::output::{Output, print_json};
use crate::render;

#[derive(Subcommand, Debug)]
pub(crate) enum RecipientsCommand {
    /// Register a recipient and their ordered sensors.
    Create {
        /// The clinic's code (unique).
        #[arg(long)]
        code: String,
        /// Display name.
        #[arg(long)]
        name: String,
        /// Ordered sensors: NAME:SITE,NAME:SITE,… (site optional).
        #[arg(long)]
        sensors: String,
        #[arg(long, default_value = "")]
        notes: String,
        /// The clinic (display name or clinics/ID); an admin's recipient
        /// otherwise belongs to no clinic, a clinician's to theirs.
        #[arg(long)]
        clinic: Option<String>,
    },
    List,
    /// One recipient (code, ID or recipients/ID).
    Show {
        id: String,
    },
}

fn parse_sensors(spec: &str) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, site) = match item.split_once(':') {
            Some((n, s)) => (n.trim(), s.trim()),
            None => (item, ""),
        };
        if name.is_empty() {
            bail!("--sensors: {item:?} has no sensor name (expected NAME:SITE)");
        }
        out.push((name.to_string(), site.to_string()));
    }
    if out.is_empty() {
        bail!("--sensors: at least one sensor, e.g. s1:right-chest,s2:left-chest");
    }
    Ok(out)
}

/// The recipient name for what a user typed: a code (`SCI-003`), an ID or
/// `recipients/ID`.
pub(crate) async fn resolve_recipient(client: &Client, which: &str) -> Result<String> {
    Ok(client.find_recipient(which).await?.name)
}

/// Rewrites a `--recipient` the user typed as a code into its name, in
/// place; an ID or full name is left for the server to answer for.
pub(crate) async fn resolve_in_place(client: &Client, which: Option<&mut String>) -> Result<()> {
    if let Some(w) = which {
        *w = client.recipient_ref(w).await?;
    }
    Ok(())
}

pub(crate) async fn run(client: &Client, out: Output, c: RecipientsCommand) -> Result<()> {
    match c {
        RecipientsCommand::Create {
            code,
            name,
            sensors,
            notes,
            clinic,
        } => {
            let clinic = match clinic {
                Some(c) => client.find_clinic(&c).await?.name,
                None => String::new(),
            };
            let r = client
                .create_recipient(NewRecipient {
                    external_code: code,
                    display_name: name,
                    sensors: parse_sensors(&sensors)?,
                    notes,
                    clinic,
                })
                .await?;
            if out.json {
                print_json(&render::recipient_json(&r))?;
            } else {
                println!("{}", r.name);
            }
        }
        RecipientsCommand::List => {
            let rs = client.list_recipients().await?;
            if out.json {
                print_json(&Value::Array(
                    rs.iter().map(render::recipient_json).collect(),
                ))?;
            } else {
                print!("{}", render::recipients_table(&rs));
            }
        }
        RecipientsCommand::Show { id } => {
            let r = client.find_recipient(&id).await?;
            if out.json {
                print_json(&render::recipient_json(&r))?;
            } else {
                print!("{}", render::recipient_text(&r));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensors_parse() {
        assert_eq!(
            parse_sensors("s1:right chest, s2").unwrap(),
            vec![
                ("s1".to_string(), "right chest".to_string()),
                ("s2".to_string(), String::new())
            ]
        );
        assert!(parse_sensors("").is_err());
        assert!(parse_sensors(":x").is_err());
    }
}
