//! The end-to-end tests, one binary: a real server on an ephemeral port, a
//! real SQLite file, the generated gRPC clients over TCP (the harness is the
//! `trunkcal_e2e` library). One module per area:
//!
//! - [`sessions`]: uploads, refusals naming the field, durability.
//! - [`calibrations`]: fits as jobs, evaluation, activation and rollback.
//! - [`own_prior`]: a goniometer fit leaning on the recipient's motion-capture
//!   version (run inside `calibrations`' test).
//! - [`jobs`]: cancelling queued and running jobs.
//! - [`fuse`]: the Fuse stream's per-frame errors, recording and limits.
//! - [`errors`]: codes for unknown ids, bad names, conflicts; pagination.
//! - [`health`]: health checking and reflection.
//! - [`harness`]: the shared harness as the CLI's blocking tests use it.
//! - [`access`]: tokens, roles and the same rule for every RPC.
//! - [`limits`]: the configurable limits.
//! - [`hostile_input`]: every free-text field bounded, short errors
//!   whatever was sent, recording times in range.
//! - [`overload`]: memory in flight, the Fuse rate and recording bounds,
//!   the upload idle limit, stream opens without the database.
//! - [`drift`]: months of wear through the drift monitor, re-weighting and
//!   refitting moved modules.
//! - [`retries`]: request ids (AIP-155): a retry acts once, per caller.
//! - [`outage`]: a server whose PostgreSQL stops and starts again.
//!
//! The access matrix and the Fuse path (upload → calibrate → activate →
//! Fuse) also run with the store on PostgreSQL (`…_on_postgres`, the same
//! test code); the rest runs on SQLite only, to keep CI short.
//!
//! [`support`] holds what several areas share.

mod access;
mod calibrations;
mod dashboard;
mod drift;
mod errors;
mod fuse;
mod harness;
mod health;
mod hostile_input;
mod jobs;
mod limits;
mod outage;
mod overload;
mod own_prior;
mod retries;
mod sessions;
mod support;
