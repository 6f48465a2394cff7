//! `trunkcal-server`: serve (the default), or administer the database
//! offline (`token create`, `backup`, `migrate`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use trunkcal_server::auth::{generate_secret, hash_secret};
use trunkcal_server::config::Config;
use trunkcal_server::service::Server;
use trunkcal_server::store::{
    DEFAULT_PG_POOL_SIZE, Database, NewToken, Store, StoreError, TokenScope, UnixMs,
};

#[derive(Parser, Debug)]
#[command(
    name = "trunkcal-server",
    version,
    about = "The trunkcal calibration service"
)]
struct Cli {
    #[command(flatten)]
    serve: Config,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Bearer tokens, created directly on the database (works offline: this
    /// is how the first admin token is made).
    Token {
        #[command(subcommand)]
        command: TokenCommand,
    },
    /// Applies pending migrations to the database (SQLite file or
    /// PostgreSQL URL) and exits; the server also migrates on start.
    Migrate {
        #[arg(long, env = "TRUNKCAL_DB", default_value = "./trunkcal.db")]
        db: Database,
    },
    /// A consistent copy of a SQLite database, safe while the server runs
    /// (PostgreSQL: use pg_dump).
    Backup {
        #[arg(long, env = "TRUNKCAL_DB", default_value = "./trunkcal.db")]
        db: Database,
        /// Where to write the copy; must not exist.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum RoleArg {
    Admin,
    Clinician,
    Device,
}

#[derive(Subcommand, Debug)]
enum TokenCommand {
    /// Creates a token and prints its secret, alone, on the last line of
    /// stdout. The secret is shown once; only its hash is stored.
    Create {
        #[arg(long, env = "TRUNKCAL_DB", default_value = "./trunkcal.db")]
        db: Database,
        #[arg(long, value_enum)]
        role: RoleArg,
        /// Clinician tokens: the clinic, by display name, ID or clinics/ID.
        #[arg(long)]
        clinic: Option<String>,
        /// Device tokens: the recipient, by ID or recipients/ID.
        #[arg(long)]
        recipient: Option<String>,
        #[arg(long, default_value = "")]
        label: String,
        /// Lifetime, e.g. `90days`; default: no expiry.
        #[arg(long, value_parser = humantime::parse_duration)]
        ttl: Option<Duration>,
    },
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    match run(Cli::parse()).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // One line, whatever RUST_BACKTRACE says.
            eprintln!("error: {}", one_line(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, each cause once: the server's error
/// types already name their cause in their message, and `{:#}` would print
/// it a second time.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

async fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => serve(cli.serve).await,
        Some(Command::Migrate { db }) => {
            Store::open_database(&db, None, 1)
                .await
                .with_context(|| format!("migrating {db}"))?;
            println!("{db}: migrations applied");
            Ok(())
        }
        Some(Command::Backup { db, out }) => {
            let Database::Sqlite(db) = db else {
                bail!(
                    "backup copies a SQLite database; back up PostgreSQL with pg_dump \
                     (see the README's \"PostgreSQL and replicas\")"
                );
            };
            if !db.exists() {
                bail!("database {} does not exist", db.display());
            }
            if out.exists() {
                bail!(
                    "{} already exists; a backup never overwrites",
                    out.display()
                );
            }
            let store = Store::open(&db)
                .await
                .with_context(|| format!("opening {}", db.display()))?;
            store
                .backup_to(&out)
                .await
                .with_context(|| format!("writing {}", out.display()))?;
            let copy = Store::open(&out).await?;
            let check = copy.integrity_check().await?;
            if check != "ok" {
                bail!("the copy failed its integrity check: {check}");
            }
            println!("wrote {} (integrity_check: ok)", out.display());
            Ok(())
        }
        Some(Command::Token {
            command:
                TokenCommand::Create {
                    db,
                    role,
                    clinic,
                    recipient,
                    label,
                    ttl,
                },
        }) => {
            let store = Store::open_database(&db, None, DEFAULT_PG_POOL_SIZE.min(2))
                .await
                .with_context(|| format!("opening {db}"))?;
            let scope = match (role, clinic, recipient) {
                (RoleArg::Admin, None, None) => TokenScope::Admin,
                (RoleArg::Clinician, Some(c), None) => {
                    let id = match store.find_clinic_id(&c).await {
                        Err(StoreError::NotFound { .. }) => bail!(
                            "--clinic: no clinic is named {c:?} (give its display name or clinics/ID; \
                             `trunkcal clinics list` shows them, `trunkcal clinics create NAME` makes one)"
                        ),
                        r => r?,
                    };
                    TokenScope::Clinic(id)
                }
                (RoleArg::Device, None, Some(r)) => {
                    TokenScope::Recipient(r.strip_prefix("recipients/").unwrap_or(&r).to_string())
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
            let secret = generate_secret();
            let token = store
                .insert_token(
                    NewToken {
                        scope,
                        label,
                        expires_at: ttl.map(|d| UnixMs::now().plus(d)),
                        created_by: "cli:token-create".into(),
                    },
                    &hash_secret(&secret),
                )
                .await?;
            eprintln!(
                "created tokens/{} ({}); the secret below is shown once",
                token.id,
                token.scope.role().as_str()
            );
            println!("{secret}");
            Ok(())
        }
    }
}

async fn serve(config: Config) -> Result<()> {
    trunkcal_server::telemetry::init(config.log_format);
    let server = Server::build(config).await?;
    let shutdown = server.shutdown_token();
    tokio::spawn(async move {
        wait_for_signal().await;
        shutdown.cancel();
    });
    server.run().await?;
    Ok(())
}

async fn wait_for_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing a SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

#[cfg(test)]
mod tests {
    use super::one_line;

    #[test]
    fn a_cause_already_in_the_message_is_printed_once() {
        let bind = trunkcal_server::service::ServerError::Bind {
            addr: "127.0.0.1:1".parse().unwrap(),
            source: std::io::Error::from(std::io::ErrorKind::AddrInUse),
        };
        let e = anyhow::Error::new(bind).context("starting the server");
        let line = one_line(&e);
        assert_eq!(line.matches("address in use").count(), 1, "{line}");
        assert!(
            line.starts_with("starting the server: cannot listen on 127.0.0.1:1: "),
            "{line}"
        );
    }
}
