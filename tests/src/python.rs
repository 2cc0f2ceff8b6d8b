//! The third-party clients of the tests: Python packages from the virtual
//! environment `.ci/run` installs (`target/py-venv`, pinned in
//! `tests/python/requirements.txt`), and the scripts in `tests/python/`.

use std::path::PathBuf;
use std::process::Command;

use crate::stack;

/// The venv's python; `None` (the test is skipped, and says so) only outside CI.
pub fn python() -> Option<PathBuf> {
    let py = stack::workspace_dir().join("target/py-venv/bin/python");
    if py.is_file() {
        return Some(py);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "{} is missing: .ci/run installs it (python3 -m venv target/py-venv && \
         target/py-venv/bin/pip install -r tests/python/requirements.txt)",
        py.display()
    );
    eprintln!(
        "SKIPPED: no {} (install it as .ci/run does to run this test)",
        py.display()
    );
    None
}

/// A script of `tests/python/`.
pub fn script(name: &str) -> PathBuf {
    stack::workspace_dir().join("tests/python").join(name)
}

/// Runs `py ARGS`; its stdout as JSON (the test fails if it fails).
pub fn run_python(py: &PathBuf, args: &[&str]) -> serde_json::Value {
    let out = Command::new(py)
        .args(args)
        .output()
        .expect("run the venv's python");
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{args:?} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}
