//! A typed async client of the trunkcal gRPC service.
//!
//! [`Client`] wraps one [`tonic::transport::Channel`] and the generated
//! service clients; each service's methods are in the file named after it.
//! Methods return the protobuf messages of `trunkcal_proto::v1` (re-exported
//! as [`crate::pb`]) or, where a Rust type is more useful (a [`Session`] read
//! back), the engine's types. List methods follow `next_page_token` and
//! return every item.
//!
//! Errors are [`crate::ClientError`]: an unreachable server, a refused TLS
//! handshake, a gRPC status (with its canonical code name), a bad CSV file,
//! or a reply that breaks the protocol.
//!
//! Mutating calls (create a recipient, upload, start, activate, the drift
//! actions) send one request id per logical request and are retried on
//! UNAVAILABLE with the same id, so a retry never acts twice
//! ([`RetryPolicy`], [`Client::with_retry`]).
//!
//! How the channel is opened (TLS, a trusted CA) and the bearer token sent
//! with every request are [`crate::transport`]'s.
//!
//! [`Session`]: trunkcal_engine::session::Session

mod admin;
mod calibrations;
mod client;
mod drift;
mod fuse;
mod jobs;
mod recipients;
mod retry;
mod sessions;

pub use admin::TokenScopeSpec;
pub use client::{Client, drive};
pub use fuse::{
    FuseEvent, FuseOptions, FuseReceiver, FuseResult, FuseSender, FuseStream, fuse_frames_of,
};
pub use recipients::NewRecipient;
pub use retry::{RetryPolicy, new_request_id};
pub use sessions::{
    AsSession, UPLOAD_CHUNK_FRAMES, UploadOptions, estimate_sample_rate, reorder_sensors,
};
