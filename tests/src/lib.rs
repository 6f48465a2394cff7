//! Harness for the end-to-end tests, the load test and the CLI's tests: a
//! real `trunkcal-server` (the library's `Server`, the same one the binary
//! runs) on an ephemeral loopback port with a temporary SQLite file (or a
//! fresh database on a throwaway PostgreSQL cluster: [`Setup::postgres`]),
//! and the generated gRPC clients talking to it over TCP.
//!
//! # Starting a server
//! - Async tests (`#[tokio::test]`): [`TestServer::start`]`(db)` or
//!   [`TestServer::start_with`]`(config)` when the test owns the files;
//!   [`TestServer::setup`]`()` for a server in a temporary directory of its
//!   own, with [`Setup::auth`] (bearer tokens required), [`Setup::tls`] (a
//!   certificate made here for `localhost`) and [`Setup::config`] for the
//!   rest, then [`Setup::start`]. [`TestServer::stop`] shuts down and waits;
//!   dropping it only cancels.
//! - Blocking tests (`#[test]`, e.g. running the `trunkcal` binary with
//!   assert_cmd): [`BlockingServer::start`]`()`,
//!   [`BlockingServer::start_with`]`(config)` or [`Setup::blocking`]. The
//!   server runs on a runtime the value owns; [`BlockingServer::block_on`]
//!   runs async code (a typed client) on it; dropping it stops both.
//!
//! # Talking to it
//! [`TestServer::url`] (`http://127.0.0.1:{port}`, or
//! `https://localhost:{port}` with TLS), [`TestServer::ca_file`] (the
//! certificate to trust, e.g. `--ca`), [`TestServer::channel`] and
//! [`TestServer::clients`] (every service's client on one channel, TLS
//! handled). Tokens: [`TestServer::mint_token`] with a [`TokenFor`]
//! (admin, clinician of `clinics/{id}`, device of `recipients/{id}`) stores
//! one in the running server's database and returns its secret;
//! [`bootstrap_admin`] does it on a database no server has opened yet, as
//! `trunkcal-server token create` does. [`req`] puts a token on a request.
//!
//! # Waiting
//! [`wait_until`] polls a condition with a deadline; tests use it instead of
//! sleeping for something to have happened.

mod browser;
mod firefox;
mod http;
pub mod load;
mod rpc;
mod server;
mod tls;
mod wait;
mod websocket;

pub use browser::Browser;
pub use firefox::Firefox;
pub use http::{HttpReply, http, http_stalled};
pub use rpc::{
    Clients, activate, create_recipient, fuse_batch, fuse_frame, fuse_frames, fuse_open, get_job,
    header, open_fuse, recipient_request, req, same_bits, start_calibration, upload,
    upload_messages, wait_for_job,
};
pub use server::{
    BlockingServer, Setup, TestServer, TokenFor, bootstrap_admin, bootstrap_admin_on,
    postgres_database,
};
pub use tls::{TLS_DOMAIN, TlsFiles};
pub use trunkcal_proto::wire::frames_pb;
pub use wait::{Ready, wait_until};
