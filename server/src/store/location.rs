//! Where the store lives: a SQLite file or a PostgreSQL URL (`--db`).

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

/// Connections a replica keeps to PostgreSQL unless `--db-pool-size` says.
pub const DEFAULT_PG_POOL_SIZE: u32 = 10;

/// `--db`: a `postgres://` or `postgresql://` URL, else a SQLite file path.
#[derive(Clone, PartialEq, Eq)]
pub enum Database {
    Sqlite(PathBuf),
    Postgres(String),
}

impl Database {
    /// The SQLite file, `None` on PostgreSQL.
    pub fn sqlite_path(&self) -> Option<&std::path::Path> {
        match self {
            Database::Sqlite(p) => Some(p),
            Database::Postgres(_) => None,
        }
    }

    pub fn is_postgres(&self) -> bool {
        matches!(self, Database::Postgres(_))
    }
}

impl FromStr for Database {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.get(..13).unwrap_or(s).to_ascii_lowercase();
        Ok(
            if lower.starts_with("postgres://") || lower.starts_with("postgresql://") {
                Database::Postgres(s.to_string())
            } else {
                Database::Sqlite(PathBuf::from(s))
            },
        )
    }
}

impl From<PathBuf> for Database {
    fn from(p: PathBuf) -> Self {
        Database::Sqlite(p)
    }
}

impl From<&std::path::Path> for Database {
    fn from(p: &std::path::Path) -> Self {
        Database::Sqlite(p.to_path_buf())
    }
}

/// The path, or the URL without its password (logs and errors show this).
impl fmt::Display for Database {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Database::Sqlite(p) => write!(f, "{}", p.display()),
            Database::Postgres(url) => f.write_str(&redact(url)),
        }
    }
}

impl fmt::Debug for Database {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Database({self})")
    }
}

/// `postgres://user:secret@host/db` → `postgres://user:***@host/db`.
fn redact(url: &str) -> String {
    let Some(scheme_end) = url.find("://").map(|i| i + 3) else {
        return url.to_string();
    };
    let rest = &url[scheme_end..];
    let authority_end = rest.find(['/', '?']).unwrap_or(rest.len());
    let authority = &rest[..authority_end];
    match (authority.rfind('@'), authority.find(':')) {
        (Some(at), Some(colon)) if colon < at => format!(
            "{}{}:***{}",
            &url[..scheme_end],
            &authority[..colon],
            &rest[at..]
        ),
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_postgres_and_the_rest_are_files() {
        assert_eq!(
            "postgresql://u@h/db".parse::<Database>().unwrap(),
            Database::Postgres("postgresql://u@h/db".into())
        );
        assert!("POSTGRES://h/db".parse::<Database>().unwrap().is_postgres());
        assert_eq!(
            "./trunkcal.db".parse::<Database>().unwrap(),
            Database::Sqlite("./trunkcal.db".into())
        );
    }

    #[test]
    fn the_password_never_shows() {
        let db: Database = "postgres://app:s3cret@db.example:5432/tc?sslmode=require"
            .parse()
            .unwrap();
        assert_eq!(
            db.to_string(),
            "postgres://app:***@db.example:5432/tc?sslmode=require"
        );
        assert_eq!(
            "postgres://app@h/tc"
                .parse::<Database>()
                .unwrap()
                .to_string(),
            "postgres://app@h/tc"
        );
    }
}
