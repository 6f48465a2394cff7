//! Scheduled online backups (`--backup-dir`, `--backup-every`,
//! `--backup-keep`): a consistent copy of the database while the server
//! runs, written under a temporary name and renamed only once it is
//! complete and verified, so a backup file that exists is always whole.
//! The newest `keep` are kept.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::store::{Store, StoreError, UnixMs};

const PREFIX: &str = "trunkcal-backup-";
const SUFFIX: &str = ".db";
/// A copy being written; a crash can leave one, which the next start removes.
const PARTIAL: &str = ".partial";

#[derive(Debug, thiserror::Error)]
pub enum BackupError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("writing {path}: {source}")]
    Store {
        path: String,
        #[source]
        source: StoreError,
    },
    #[error("{path} failed its check: {result}")]
    Check { path: String, result: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BackupError + '_ {
    move |source| BackupError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Where and how often.
#[derive(Clone, Debug)]
pub(crate) struct BackupPlan {
    pub(crate) dir: PathBuf,
    pub(crate) every: Duration,
    pub(crate) keep: usize,
}

/// The file name of a backup started at `at`: zero-padded milliseconds, so
/// names sort by time.
fn name_at(at: UnixMs) -> String {
    format!("{PREFIX}{:015}{SUFFIX}", at.0.max(0))
}

/// The finished backups in `dir`, oldest first.
pub(crate) fn list(dir: &Path) -> Result<Vec<PathBuf>, BackupError> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(PREFIX) && name.ends_with(SUFFIX) {
            found.push(entry.path());
        }
    }
    found.sort();
    Ok(found)
}

/// Makes `dir` if needed, checks it takes files, and removes copies a crash
/// left half-written: done at start, so a bad `--backup-dir` stops the
/// server instead of failing quietly every `--backup-every`.
pub(crate) fn prepare(dir: &Path) -> Result<(), BackupError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let probe = dir.join(format!(".{PREFIX}probe"));
    std::fs::write(&probe, b"").map_err(io(&probe))?;
    std::fs::remove_file(&probe).map_err(io(&probe))?;
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let path = entry.map_err(io(dir))?.path();
        if path.to_string_lossy().ends_with(PARTIAL) {
            std::fs::remove_file(&path).map_err(io(&path))?;
            info!(path = %path.display(), "removed a backup a previous process left unfinished");
        }
    }
    Ok(())
}

/// One backup: `VACUUM INTO` a temporary name, `quick_check` it, make room
/// (the oldest beyond `keep - 1` go), then rename it into place and sync
/// the directory. Returns the backup's path.
pub(crate) async fn backup_once(
    store: &Store,
    dir: &Path,
    keep: usize,
) -> Result<PathBuf, BackupError> {
    let name = name_at(UnixMs::now());
    let done = dir.join(&name);
    let partial = dir.join(format!(".{name}{PARTIAL}"));
    // VACUUM INTO refuses an existing file.
    let _ = std::fs::remove_file(&partial);
    let result = write_checked(store, &partial).await;
    if let Err(e) = result {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    // Pruned before the rename, so at most `keep` finished backups exist
    // at any moment.
    let old = list(dir)?;
    for path in old.iter().take((old.len() + 1).saturating_sub(keep)) {
        std::fs::remove_file(path).map_err(io(path))?;
    }
    std::fs::rename(&partial, &done).map_err(io(&done))?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))?;
    Ok(done)
}

async fn write_checked(store: &Store, partial: &Path) -> Result<(), BackupError> {
    let store_err = |source| BackupError::Store {
        path: partial.display().to_string(),
        source,
    };
    store.backup_to(partial).await.map_err(store_err)?;
    std::fs::File::open(partial)
        .and_then(|f| f.sync_all())
        .map_err(io(partial))?;
    let result = Store::quick_check_file(partial).await.map_err(store_err)?;
    if result != "ok" {
        return Err(BackupError::Check {
            path: partial.display().to_string(),
            result,
        });
    }
    Ok(())
}

/// Backs up at start and then every `plan.every` until shutdown. A failed
/// backup (a full disk, say) is logged and retried at the next tick; it
/// never stops the service.
pub(crate) async fn run(store: Store, plan: BackupPlan, shutdown: CancellationToken) {
    let mut tick = tokio::time::interval(plan.every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = shutdown.cancelled() => return,
        }
        match backup_once(&store, &plan.dir, plan.keep).await {
            Ok(path) => {
                let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
                info!(path = %path.display(), bytes, "backup written");
            }
            Err(e) => warn!(error = %e, "backup failed; retrying at the next --backup-every"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn backups_are_whole_checked_and_only_the_newest_kept() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(&dir.path().join("live.db")).await.unwrap();
        let backups = dir.path().join("backups");
        prepare(&backups).unwrap();
        // A copy a crash left half-written goes at the next start.
        std::fs::write(
            backups.join(format!(".{PREFIX}1{SUFFIX}{PARTIAL}")),
            b"torn",
        )
        .unwrap();
        prepare(&backups).unwrap();
        assert_eq!(std::fs::read_dir(&backups).unwrap().count(), 0);

        let mut made = Vec::new();
        for _ in 0..4 {
            let path = backup_once(&store, &backups, 2).await.unwrap();
            assert_eq!(Store::quick_check_file(&path).await.unwrap(), "ok");
            made.push(path);
            // Names are per millisecond.
            let now = UnixMs::now();
            while UnixMs::now().0 == now.0 {
                std::thread::yield_now();
            }
        }
        assert_eq!(list(&backups).unwrap(), made[2..].to_vec());
    }

    #[test]
    fn names_sort_by_time() {
        assert!(name_at(UnixMs(999)) < name_at(UnixMs(1000)));
        assert_eq!(name_at(UnixMs(5)), "trunkcal-backup-000000000000005.db");
    }
}
