//! Captures the git commit the daemon is built from, for the frame files' `software`
//! record: `POSTFITD_GIT_COMMIT` set in the environment (e.g. by a Docker build, whose
//! context has no `.git/`), else `git rev-parse HEAD`, else `unknown` (built outside a
//! git checkout, or without git): never an error, never empty.

use std::path::PathBuf;
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=POSTFITD_GIT_COMMIT");
    println!("cargo:rerun-if-changed=build.rs");
    let commit = match std::env::var("POSTFITD_GIT_COMMIT") {
        Ok(given) if !given.trim().is_empty() => given.trim().to_owned(),
        _ => git_head().unwrap_or_else(|| "unknown".to_owned()),
    };
    println!("cargo:rustc-env=POSTFITD_GIT_COMMIT={commit}");
}

/// The commit checked out, watching the files that change with it (HEAD, the branch's
/// ref, packed refs) so that a new commit rebuilds; `None` outside git.
fn git_head() -> Option<String> {
    let git = |args: &[&str]| -> Option<String> {
        let out = Command::new("git").args(args).output().ok()?;
        out.status.success().then_some(())?;
        let text = String::from_utf8(out.stdout).ok()?;
        Some(text.trim().to_owned()).filter(|t| !t.is_empty())
    };
    let commit = git(&["rev-parse", "HEAD"])?;
    // Only files that exist: cargo reruns a build script watching a missing one on
    // every build.
    let watch = |path: PathBuf| {
        if path.exists() {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    };
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        watch(PathBuf::from(dir).join("HEAD"));
    }
    if let Some(common) = git(&["rev-parse", "--git-common-dir"]) {
        let common = PathBuf::from(common);
        watch(common.join("packed-refs"));
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch(common.join(branch));
        }
    }
    Some(commit)
}
