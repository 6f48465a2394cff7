//! The trunkcal client: Session CSV files, the engine on local files, and a
//! typed client of the gRPC service with the CLI commands built on it.

pub mod cli;
pub mod companion;
pub mod csv;
pub mod demo;
pub mod drift;
pub mod fusing;
pub mod local;
pub mod plot;
pub mod progress;
pub mod remote;
pub mod render;
pub mod transport;

pub use remote::{Client, ClientError};
pub use transport::{ConnectOptions, Token, TrustedCa};
