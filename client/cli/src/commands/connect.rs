//! The flags every server command shares, and connecting by them.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;
use trunkcal::Client;
use trunkcal::remote::RetryPolicy;
use trunkcal::transport::{ConnectOptions, Token, TrustedCa, is_https, is_local_url};

/// The CLI's default server.
const DEFAULT_SERVER: &str = "http://127.0.0.1:50051";

/// The help heading of the options every server command shares.
pub(crate) const SERVER_OPTIONS: &str = "Server options (every command but `local`)";

/// Options every server command shares.
#[derive(Args, Debug, Clone)]
#[command(next_help_heading = SERVER_OPTIONS)]
pub(crate) struct ServerArgs {
    /// The trunkcal server: http://HOST:PORT, or https://HOST:PORT for TLS.
    #[arg(long, global = true, env = "TRUNKCAL_SERVER", default_value = DEFAULT_SERVER)]
    server: String,
    /// How long to wait for the server to answer a connection.
    #[arg(
        long,
        global = true,
        alias = "timeout",
        default_value = "5s",
        value_parser = humantime::parse_duration
    )]
    connect_timeout: Duration,
    /// Bearer token sent with every request (its value is never printed).
    #[arg(
        long,
        global = true,
        env = "TRUNKCAL_TOKEN",
        hide_env_values = true,
        value_name = "TOKEN"
    )]
    token: Option<Token>,
    /// For an https:// server: trust this PEM CA (or self-signed server)
    /// certificate instead of the system's roots.
    #[arg(long, global = true, env = "TRUNKCAL_CA", value_name = "FILE")]
    ca: Option<PathBuf>,
    /// For an https:// server: the name its certificate must carry, when it
    /// is not the URL's host (e.g. the URL has an IP address).
    #[arg(long, global = true, env = "TRUNKCAL_TLS_DOMAIN", value_name = "NAME")]
    tls_domain: Option<String>,
    /// Times a call that changes something (create, upload, start,
    /// activate, the drift actions) is sent again after UNAVAILABLE, with
    /// the same request id so the server acts once; 0: never.
    #[arg(long, global = true, env = "TRUNKCAL_RETRIES", default_value_t = 4)]
    retries: u32,
    /// The wait before the first retry; it doubles (with jitter) each retry,
    /// up to 8 s.
    #[arg(
        long,
        global = true,
        env = "TRUNKCAL_RETRY_BACKOFF",
        default_value = "250ms",
        value_parser = humantime::parse_duration
    )]
    retry_backoff: Duration,
}

impl ServerArgs {
    /// The connection options these flags give: the token checked, the CA
    /// file read. Errors name the flag or the file, never the token.
    fn connect_options(&self) -> Result<ConnectOptions> {
        let mut opts = ConnectOptions::new().timeout(self.connect_timeout);
        if let Some(t) = &self.token {
            t.validate().context("--token (or TRUNKCAL_TOKEN)")?;
            opts.token = Some(t.clone());
        }
        if let Some(path) = &self.ca {
            opts.ca = Some(TrustedCa::from_file(path).context("--ca (or TRUNKCAL_CA)")?);
        }
        opts.tls_domain = self.tls_domain.clone();
        Ok(opts)
    }

    pub(crate) fn server(&self) -> &str {
        &self.server
    }

    /// Connects, trying again for up to `wait` while the server cannot be
    /// reached (a server started a moment ago in the same script). Other
    /// failures (TLS, a bad token) are reported at once.
    pub(crate) async fn connect_waiting(&self, wait: Duration) -> Result<Client> {
        let until = std::time::Instant::now() + wait;
        loop {
            match self.connect().await {
                Err(e)
                    if std::time::Instant::now() < until
                        && e.downcast_ref::<trunkcal::ClientError>().is_some_and(|c| {
                            matches!(c, trunkcal::ClientError::Connect { .. })
                        }) =>
                {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
                r => return r,
            }
        }
    }

    /// Connects as the flags say. A token about to travel unencrypted off
    /// this machine is warned about (once, on stderr).
    pub(crate) async fn connect(&self) -> Result<Client> {
        let opts = self.connect_options()?;
        if opts.token.is_some() && !is_https(&self.server) && !is_local_url(&self.server) {
            eprintln!(
                "warning: the bearer token is sent unencrypted to {}: use an https:// server URL",
                self.server
            );
        }
        let retry = RetryPolicy {
            max_attempts: self.retries.saturating_add(1),
            initial_backoff: self.retry_backoff,
            ..RetryPolicy::default()
        };
        let client = Client::connect_with(&self.server, &opts).await?;
        // Plaintext HTTP/2 connects lazily: against a TLS port the first call
        // would fail with a bare "transport error", so ask the port now.
        if !is_https(&self.server)
            && !self.server.starts_with("unix:")
            && trunkcal::transport::answers_tls(&self.server, opts.timeout).await
        {
            let rest = self
                .server
                .split_once("://")
                .map_or(self.server.as_str(), |(_, r)| r);
            anyhow::bail!(
                "{} serves TLS: use https://{rest} (with --ca FILE for a private or self-signed \
                 certificate)",
                self.server
            );
        }
        Ok(client.with_retry(retry))
    }
}
