//! The trunkcal client library, for a phone companion, a clinic dashboard or
//! a lab script: Session CSV files ([`csv`]), a typed client of the gRPC
//! service ([`remote`]) over a channel with TLS and a bearer token
//! ([`transport`]), its errors ([`error`]) and the wire conversions of
//! `trunkcal-proto` ([`wire`], [`pb`]). No server, database or command-line
//! code comes along: the `trunkcal` CLI is the `trunkcal-cli` package.

pub mod csv;
pub mod error;
pub mod names;
pub mod remote;
pub mod transport;

pub use error::{ClientError, Result};
pub use remote::Client;
pub use transport::{ConnectOptions, Token, TrustedCa};
pub use trunkcal_proto::v1 as pb;
pub use trunkcal_proto::wire;
