//! The paper figures as PNG files (to be written).

use std::path::{Path, PathBuf};

use crate::experiment::{MethodResult, Scenario};

/// Writes the figures into `dir`.
///
/// # Errors
/// A file that cannot be written.
pub fn write_all(
    dir: &Path,
    _base: &Scenario,
    _runs: &[(Scenario, Vec<MethodResult>)],
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    Ok(Vec::new())
}
