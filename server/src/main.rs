//! `trunkcal-server`: parse the configuration, start logging, serve until
//! SIGINT or SIGTERM.

use anyhow::Result;
use clap::Parser;
use trunkcal_server::config::Config;
use trunkcal_server::service::Server;

#[tokio::main]
async fn main() -> Result<()> {
    let config = Config::parse();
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
