//! `trunkcal clinics …`, `trunkcal tokens …` and `trunkcal audit list`: the
//! AdminService, for an admin token. A clinic is named by its display name
//! or `clinics/ID`; a recipient by its code, ID or `recipients/ID`.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Result, bail};
use clap::{Subcommand, ValueEnum};
use serde_json::{Value, json};
use trunkcal::remote::TokenScopeSpec;
use trunkcal::{Client, pb};

use super::recipients::resolve_recipient;
use crate::output::{Output, print_json};
use crate::render::admin as render;

#[derive(Subcommand, Debug)]
pub(crate) enum ClinicsCommand {
    /// Create a clinic; prints its name (clinics/ID).
    Create {
        /// The clinic's display name (unique), e.g. north.
        display_name: String,
    },
    List,
}

#[derive(Copy, Clone, Debug, ValueEnum)]
pub(crate) enum RoleArg {
    Admin,
    Clinician,
    Device,
}

#[derive(Subcommand, Debug)]
pub(crate) enum TokensCommand {
    /// Create a token and print its secret alone on the last line of stdout
    /// (shown once; the server keeps only its hash).
    Create {
        #[arg(long, value_enum)]
        role: RoleArg,
        /// Clinician tokens: the clinic, by display name or clinics/ID.
        #[arg(long)]
        clinic: Option<String>,
        /// Device tokens: the recipient, by code (SCI-003), ID or
        /// recipients/ID.
        #[arg(long)]
        recipient: Option<String>,
        #[arg(long, default_value = "")]
        label: String,
        /// Lifetime, e.g. `90days`; default: no expiry.
        #[arg(long, value_parser = humantime::parse_duration)]
        ttl: Option<Duration>,
    },
    /// Every token, with its scope and whether it is valid, expired or
    /// revoked (secrets are never shown).
    List,
    /// Revoke a token (ID or tokens/ID); revoking twice changes nothing.
    Revoke { name: String },
}

#[derive(Subcommand, Debug)]
pub(crate) enum AuditCommand {
    /// The audit trail, oldest first. The filters are applied by the CLI
    /// to the whole trail.
    List {
        /// Only this actor (e.g. token:ID, cli:token-create).
        #[arg(long)]
        actor: Option<String>,
        /// Only this action (create_clinic, create_token, revoke_token,
        /// activate_calibration, cancel_job, delete_recipient, …).
        #[arg(long)]
        action: Option<String>,
        /// Only targets equal to or under this name (recipients/ID also
        /// matches its calibrations).
        #[arg(long)]
        target: Option<String>,
        /// Only events at or after this time: RFC 3339
        /// (2026-12-01T00:00:00Z) or an age (7days).
        #[arg(long)]
        since: Option<String>,
        /// Only the newest N events (after the other filters).
        #[arg(long)]
        last: Option<usize>,
    },
}

pub(crate) async fn clinics(client: &Client, out: Output, c: ClinicsCommand) -> Result<()> {
    match c {
        ClinicsCommand::Create { display_name } => {
            let clinic = client.create_clinic(&display_name).await?;
            if out.json {
                print_json(&render::clinic_json(&clinic))?;
            } else {
                println!("{}", clinic.name);
            }
        }
        ClinicsCommand::List => {
            let cs = client.list_clinics().await?;
            if out.json {
                print_json(&Value::Array(cs.iter().map(render::clinic_json).collect()))?;
            } else {
                print!("{}", render::clinics_table(&cs));
            }
        }
    }
    Ok(())
}

pub(crate) async fn tokens(client: &Client, out: Output, c: TokensCommand) -> Result<()> {
    match c {
        TokensCommand::Create {
            role,
            clinic,
            recipient,
            label,
            ttl,
        } => {
            let scope = match (role, clinic, recipient) {
                (RoleArg::Admin, None, None) => TokenScopeSpec::Admin,
                (RoleArg::Clinician, Some(c), None) => {
                    TokenScopeSpec::Clinic(client.find_clinic(&c).await?.name)
                }
                (RoleArg::Device, None, Some(r)) => {
                    TokenScopeSpec::Recipient(resolve_recipient(client, &r).await?)
                }
                (RoleArg::Admin, _, _) => {
                    bail!("an admin token takes neither --clinic nor --recipient")
                }
                (RoleArg::Clinician, _, _) => {
                    bail!("a clinician token needs --clinic (and no --recipient)")
                }
                (RoleArg::Device, _, _) => {
                    bail!("a device token needs --recipient (and no --clinic)")
                }
            };
            let ttl_seconds = match ttl {
                None => 0,
                Some(d) if d.as_secs() == 0 => bail!("--ttl: at least one second"),
                Some(d) => i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
            };
            let made = client.create_token(scope, &label, ttl_seconds).await?;
            let token = made.token.unwrap_or_default();
            if out.json {
                let mut v = render::token_json(&token);
                v["secret"] = json!(made.secret);
                print_json(&v)?;
            } else {
                eprintln!(
                    "created {} ({}); the secret below is shown once",
                    token.name,
                    render::role_name(token.role())
                );
                println!("{}", made.secret);
            }
        }
        TokensCommand::List => {
            let ts = client.list_tokens().await?;
            if out.json {
                print_json(&Value::Array(ts.iter().map(render::token_json).collect()))?;
            } else {
                print!("{}", render::tokens_table(&ts));
            }
        }
        TokensCommand::Revoke { name } => {
            let t = client.revoke_token(&name).await?;
            if out.json {
                print_json(&render::token_json(&t))?;
            } else {
                println!(
                    "{} revoked at {}",
                    t.name,
                    crate::render::time(t.revoke_time.as_ref())
                );
            }
        }
    }
    Ok(())
}

/// `--since`: a time (RFC 3339) or an age before now; seconds since the epoch.
fn parse_since(s: &str) -> Result<i64> {
    if let Ok(t) = humantime::parse_rfc3339_weak(s) {
        return Ok(t
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() as i64));
    }
    match humantime::parse_duration(s) {
        Ok(age) => {
            let t = SystemTime::now()
                .checked_sub(age)
                .unwrap_or(UNIX_EPOCH)
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs() as i64);
            Ok(t)
        }
        Err(_) => {
            bail!("--since: {s:?} is neither a time (2026-12-01T00:00:00Z) nor an age (7days)")
        }
    }
}

/// Whether `target` is `under` or a name below it (`recipients/a` covers
/// `recipients/a/calibrations/2`, not `recipients/ab`).
fn target_under(target: &str, under: &str) -> bool {
    let under = under.trim_end_matches('/');
    target == under
        || target
            .strip_prefix(under)
            .is_some_and(|rest| rest.starts_with('/'))
}

pub(crate) async fn audit(client: &Client, out: Output, c: AuditCommand) -> Result<()> {
    let AuditCommand::List {
        actor,
        action,
        target,
        since,
        last,
    } = c;
    let since = since.as_deref().map(parse_since).transpose()?;
    let mut events: Vec<pb::AuditEvent> = client
        .list_audit_events()
        .await?
        .into_iter()
        .filter(|e| actor.as_ref().is_none_or(|a| &e.actor == a))
        .filter(|e| action.as_ref().is_none_or(|a| &e.action == a))
        .filter(|e| target.as_ref().is_none_or(|t| target_under(&e.target, t)))
        .filter(|e| since.is_none_or(|s| e.time.as_ref().is_some_and(|t| t.seconds >= s)))
        .collect();
    if let Some(n) = last {
        let skip = events.len().saturating_sub(n);
        events.drain(..skip);
    }
    if out.json {
        print_json(&Value::Array(
            events.iter().map(render::audit_json).collect(),
        ))?;
    } else {
        print!("{}", render::audit_table(&events));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_match_by_whole_segments() {
        assert!(target_under("recipients/a", "recipients/a"));
        assert!(target_under("recipients/a/calibrations/2", "recipients/a/"));
        assert!(!target_under("recipients/ab", "recipients/a"));
    }

    #[test]
    fn since_takes_a_time_or_an_age() {
        assert_eq!(parse_since("1970-01-02T00:00:00Z").unwrap(), 86_400);
        let age = parse_since("1h").unwrap();
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_secs() as i64;
        assert!((now - 3600 - age).abs() <= 2);
        assert_eq!(
            parse_since("yesterday").unwrap_err().to_string(),
            "--since: \"yesterday\" is neither a time (2026-12-01T00:00:00Z) nor an age (7days)"
        );
    }
}
