//! trunkcal-server: the calibration engine (pure mathematics, no I/O), the
//! SQLite store, the durable fit worker and the gRPC service around them.

pub mod api;
pub mod auth;
pub mod config;
pub mod jobs;
pub mod monitor;
pub mod service;
pub mod store;
pub mod telemetry;
