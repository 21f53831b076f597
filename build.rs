//! Captures the git commit the daemon is built from, for the frame files' `software`
//! record: `POSTFITD_GIT_COMMIT` set in the environment (e.g. by a Docker build, whose
//! context has no `.git/`), else `git rev-parse HEAD`, else `unknown` (built outside a
//! git checkout, or without git): never an error, never empty.
//!
//! And says, as a warning on every `cargo build` and `cargo test` (cargo repeats a
//! build script's warnings), when the dashboard's browser tests will skip and why:
//! outside CI they pass without running when chromium, node or `web/node_modules` is
//! missing, and the test summary alone would not show it.

use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-env-changed=POSTFITD_GIT_COMMIT");
    println!("cargo:rerun-if-changed=build.rs");
    let commit = match std::env::var("POSTFITD_GIT_COMMIT") {
        Ok(given) if !given.trim().is_empty() => given.trim().to_owned(),
        _ => git_head().unwrap_or_else(|| "unknown".to_owned()),
    };
    println!("cargo:rustc-env=POSTFITD_GIT_COMMIT={commit}");
    browser_tests();
}

/// Only files that exist: cargo reruns a build script watching a missing one on every
/// build.
fn watch(path: &Path) {
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

/// Warns when the browser tests of `tests/it/dashboard.rs` will skip, naming how many
/// and what is missing (the checks that file's `browser_missing` makes).
fn browser_tests() {
    println!("cargo:rerun-if-env-changed=POSTFIT_CHROMIUM");
    let tests = Path::new("tests/it/dashboard.rs");
    watch(tests);
    let count = std::fs::read_to_string(tests)
        .map(|t| t.matches("async fn browser_").count())
        .unwrap_or(0);
    let chromium = PathBuf::from(
        std::env::var("POSTFIT_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()),
    );
    // What installing the missing piece changes: the file itself once it is there, its
    // folder until then.
    let installed = Path::new("web/node_modules/.package-lock.json");
    watch(if installed.exists() {
        installed
    } else {
        Path::new("web")
    });
    watch(if chromium.exists() {
        &chromium
    } else {
        chromium.parent().unwrap_or(Path::new("/"))
    });
    let node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    let missing = if !chromium.exists() {
        format!(
            "no chromium at {} (apt-get install chromium)",
            chromium.display()
        )
    } else if !node {
        "no node on PATH (apt-get install nodejs npm)".to_owned()
    } else if !Path::new("web/node_modules/playwright-core").exists() {
        "no web/node_modules (run `cd web && npm ci`)".to_owned()
    } else {
        return;
    };
    println!(
        "cargo:warning=the dashboard's {count} browser tests will be skipped, passing without running: {missing}; with CI=true they fail instead"
    );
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
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        watch(&PathBuf::from(dir).join("HEAD"));
    }
    if let Some(common) = git(&["rev-parse", "--git-common-dir"]) {
        let common = PathBuf::from(common);
        watch(&common.join("packed-refs"));
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch(&common.join(branch));
        }
    }
    Some(commit)
}
