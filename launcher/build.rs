//! Records `git describe --always --dirty` of the source as `MICROHAND_GIT_DESCRIBE` for the
//! run directory's `run.json` (absent when not built from a git checkout).

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (!s.is_empty()).then_some(s)
}

fn main() {
    if let Some(d) = git(&["describe", "--always", "--dirty"]) {
        println!("cargo:rustc-env=MICROHAND_GIT_DESCRIBE={d}");
    }
    // Rebuilt when HEAD moves (a commit or a checkout), not on every edit.
    for p in ["HEAD", "logs/HEAD"] {
        if let Some(path) = git(&["rev-parse", "--git-path", p]) {
            println!("cargo:rerun-if-changed={path}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
