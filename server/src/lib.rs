//! trunkcal-server: the gRPC service around the calibration engine
//! (`trunkcal-engine`): the SQLite store ([`store`], the only module that
//! writes SQL), the durable fit worker (`jobs`), the drift monitor
//! (`monitor`), authentication ([`auth`]) and the services (`api`, the only
//! module that turns errors into status codes) and the dashboard (`http`,
//! the page and a JSON API over the same services). [`service::Server`]
//! assembles and runs them.

pub(crate) mod api;
pub mod auth;
pub mod backup;
pub mod config;
pub(crate) mod http;
pub(crate) mod jobs;
pub(crate) mod monitor;
pub mod service;
pub mod store;
pub mod telemetry;
