pub mod csv;
pub mod local;
