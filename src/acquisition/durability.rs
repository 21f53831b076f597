//! How the frame store makes its writes durable: `fsync` of each file and of the
//! directories whose entries changed.
//!
//! The store calls a [`Durability`] for every sync instead of calling the operating
//! system directly, so that a test or a benchmark can slow a sync down or hold it
//! until it opens a gate (see `postfit-sim slow-disk` and `tests/it/slow_save.rs`),
//! and show that the device thread keeps its schedule and keeps serving while a frame
//! is written. The daemon uses [`OsDurability`] unless the daemon's `RunOptions`
//! says otherwise; there is no configuration key for it.

use std::fmt::Debug;
use std::fs::File;
use std::io;
use std::path::Path;

/// Makes written data durable. Implementations must sync for real (or delegate to
/// [`OsDurability`]): the store's crash safety rests on it.
pub trait Durability: Send + Sync + Debug {
    /// Syncs a file just written (data and metadata), as `File::sync_all`.
    ///
    /// # Errors
    /// What the operating system says.
    fn sync_file(&self, file: &File, path: &Path) -> io::Result<()>;

    /// Syncs a directory, making the entries created or renamed in it durable.
    ///
    /// # Errors
    /// What the operating system says.
    fn sync_dir(&self, dir: &Path) -> io::Result<()>;
}

/// The operating system's `fsync`, the daemon's default.
#[derive(Debug, Clone, Copy, Default)]
pub struct OsDurability;

impl Durability for OsDurability {
    fn sync_file(&self, file: &File, _path: &Path) -> io::Result<()> {
        file.sync_all()
    }

    #[cfg(unix)]
    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        File::open(dir)?.sync_all()
    }

    /// Directories cannot be opened for syncing here; renames are as durable as the
    /// file system makes them.
    #[cfg(not(unix))]
    fn sync_dir(&self, _dir: &Path) -> io::Result<()> {
        Ok(())
    }
}

/// Every sync delayed by a fixed time before the real one: a slow disk, for
/// benchmarks (`postfit-sim slow-disk`). Not for production use.
#[derive(Debug, Clone, Copy)]
pub struct SlowDurability {
    /// Added before every file and directory sync.
    pub delay: std::time::Duration,
}

impl Durability for SlowDurability {
    fn sync_file(&self, file: &File, path: &Path) -> io::Result<()> {
        std::thread::sleep(self.delay);
        OsDurability.sync_file(file, path)
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        std::thread::sleep(self.delay);
        OsDurability.sync_dir(dir)
    }
}
