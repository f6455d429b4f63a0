//! The Python interpreter of the tests that check our files with
//! independent Python tools (the `mcap` and `jsonschema` packages pinned in
//! `test-python/requirements.txt`) and of the tests that run the Python
//! bridge (`bridges/python`, the `pilco_bridge` package, with
//! `eclipse-zenoh` and `gymnasium`, pinned in the same file).
//!
//! A test that needs Python calls [`python`]. It never passes silently
//! without it:
//!
//! 1. `PILCO_PYTHON` set (what `.ci/run` does): that interpreter, checked to
//!    import the pinned packages.
//! 2. Otherwise a virtualenv under the workspace's target directory,
//!    `<target>/test-python/venv`, bootstrapped on first use with
//!    `python3 -m venv`, `pip install -r requirements.txt` and
//!    `pip install --no-deps -e bridges/python` (PyPI must be reachable
//!    then) and reused by later runs. Concurrent test binaries
//!    take turns through an exclusive file lock
//!    (`<target>/test-python/lock`); the virtualenv counts as complete only
//!    once its stamp file (the requirements it was built with, written by an
//!    atomic rename) is in place, so a bootstrap that was interrupted is
//!    redone, and a change of the pins rebuilds it.
//! 3. If neither works, the test fails with a message saying what is
//!    missing and how to install it.
//!
//! Uses only the standard library.

use std::ffi::OsString;
use std::fmt;
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The pinned packages, one requirement a line (`.ci/run` installs the same
/// file into its `.venv`).
pub const REQUIREMENTS: &str = include_str!("../requirements.txt");

/// The variable naming the interpreter to use instead of the bootstrap.
pub const PYTHON_VAR: &str = "PILCO_PYTHON";

/// The modules the checks import.
const MODULES: &str = "mcap, jsonschema, zenoh, gymnasium, pilco_bridge";

/// The Python bridge package, installed editable (`pip install -e`).
fn bridge_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../bridges/python")
}

/// Why no usable Python was found: what is missing and how to install it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Missing(String);

impl fmt::Display for Missing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Missing {}

/// The interpreter to run the Python checks with, found or bootstrapped
/// once per process (see the crate documentation).
///
/// # Panics
///
/// When there is none: the calling test then fails with [`Missing`]'s
/// message. This is a helper for tests, where a missing tool must fail.
pub fn python() -> PathBuf {
    match find() {
        Ok(p) => p.clone(),
        Err(e) => panic!("{e}"),
    }
}

/// [`python`] without the panic.
pub fn find() -> Result<&'static PathBuf, &'static Missing> {
    static PYTHON: OnceLock<Result<PathBuf, Missing>> = OnceLock::new();
    PYTHON.get_or_init(locate).as_ref()
}

fn pins() -> String {
    REQUIREMENTS
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect::<Vec<_>>()
        .join(" ")
}

fn how_to_install() -> String {
    format!(
        "The Python checks need Python 3 with {pins} and the bridge package (bridges/python). \
         Either set {PYTHON_VAR} to such an interpreter, e.g.\n    python3 -m venv .venv && \
         .venv/bin/pip install {pins} && .venv/bin/pip install --no-deps -e bridges/python && \
         export {PYTHON_VAR}=$PWD/.venv/bin/python\nor provide `python3` with its venv module \
         (Debian/Ubuntu: apt install python3-venv) and access to PyPI, so that the tests \
         bootstrap their own virtualenv under target/.",
        pins = pins()
    )
}

fn locate() -> Result<PathBuf, Missing> {
    match std::env::var_os(PYTHON_VAR).filter(|v| !v.is_empty()) {
        Some(python) => given(python),
        None => bootstrap(&target_dir().join("test-python")),
    }
}

fn given(python: OsString) -> Result<PathBuf, Missing> {
    let python = PathBuf::from(python);
    check_imports(&python).map_err(|why| {
        Missing(format!(
            "{PYTHON_VAR}={} is not usable: {why}\nInstall the packages into it with `{} -m pip \
             install {}` and `{} -m pip install --no-deps -e bridges/python`, or unset \
             {PYTHON_VAR} to let the tests bootstrap a virtualenv.",
            python.display(),
            python.display(),
            pins(),
            python.display()
        ))
    })?;
    Ok(python)
}

/// `<target>`: the directory the test executable was built under
/// (`<target>/[<triple>/]<profile>/deps/<exe>`), else `CARGO_TARGET_DIR`,
/// else the workspace's `target/`.
fn target_dir() -> PathBuf {
    if let Ok(exe) = std::env::current_exe() {
        let deps = exe.parent();
        if deps.and_then(Path::file_name).is_some_and(|n| n == "deps") {
            if let Some(target) = deps.and_then(Path::parent).and_then(Path::parent) {
                return target.to_path_buf();
            }
        }
    }
    if let Some(dir) = std::env::var_os("CARGO_TARGET_DIR").filter(|v| !v.is_empty()) {
        return PathBuf::from(dir);
    }
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    workspace.join("target")
}

fn venv_python(venv: &Path) -> PathBuf {
    venv.join("bin").join("python")
}

fn bootstrap(dir: &Path) -> Result<PathBuf, Missing> {
    let fail = |what: String| {
        Missing(format!(
            "{}\nBootstrapping failed: {what}",
            how_to_install()
        ))
    };
    fs::create_dir_all(dir).map_err(|e| fail(format!("creating {}: {e}", dir.display())))?;
    let lock_path = dir.join("lock");
    let lock = File::create(&lock_path)
        .map_err(|e| fail(format!("creating {}: {e}", lock_path.display())))?;
    // Held until the end of this function (the file closes on drop).
    lock.lock()
        .map_err(|e| fail(format!("locking {}: {e}", lock_path.display())))?;

    let venv = dir.join("venv");
    let stamp = venv.join(".pilco-requirements");
    let python = venv_python(&venv);
    if fs::read_to_string(&stamp).is_ok_and(|s| s == REQUIREMENTS) && check_imports(&python).is_ok()
    {
        return Ok(python);
    }
    if venv.exists() {
        fs::remove_dir_all(&venv)
            .map_err(|e| fail(format!("removing the stale {}: {e}", venv.display())))?;
    }
    eprintln!(
        "{PYTHON_VAR} is not set: bootstrapping {} with {} (once)",
        venv.display(),
        pins()
    );
    let requirements = dir.join("requirements.txt");
    fs::write(&requirements, REQUIREMENTS)
        .map_err(|e| fail(format!("writing {}: {e}", requirements.display())))?;
    run(Command::new("python3").arg("-m").arg("venv").arg(&venv))
        .map_err(|e| fail(format!("python3 -m venv {}: {e}", venv.display())))?;
    run(Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "-r",
        ])
        .arg(&requirements))
    .map_err(|e| fail(format!("pip install -r {}: {e}", requirements.display())))?;
    run(Command::new(&python)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "--no-deps",
            "-e",
        ])
        .arg(bridge_dir()))
    .map_err(|e| fail(format!("pip install -e {}: {e}", bridge_dir().display())))?;
    check_imports(&python).map_err(fail)?;
    let tmp = venv.join(".pilco-requirements.tmp");
    fs::write(&tmp, REQUIREMENTS)
        .and_then(|()| fs::rename(&tmp, &stamp))
        .map_err(|e| fail(format!("writing {}: {e}", stamp.display())))?;
    drop(lock);
    Ok(python)
}

fn check_imports(python: &Path) -> Result<(), String> {
    run(Command::new(python).args(["-c", &format!("import {MODULES}")]))
        .map(drop)
        .map_err(|e| format!("`{} -c \"import {MODULES}\"`: {e}", python.display()))
}

fn run(cmd: &mut Command) -> Result<Output, String> {
    let out = cmd.output().map_err(|e| e.to_string())?;
    if out.status.success() {
        Ok(out)
    } else {
        Err(format!(
            "{}\n{}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pins_are_the_ones_ci_installs() {
        assert_eq!(
            pins(),
            "mcap==1.6.0 jsonschema==4.26.0 eclipse-zenoh==1.10.2 gymnasium==1.4.0 \
             numpy==2.4.6 pytest==9.2.0"
        );
        let ci = fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.ci/run"))
            .unwrap_or_default();
        assert!(
            ci.contains("test-python/requirements.txt"),
            ".ci/run installs test-python/requirements.txt"
        );
        assert!(
            ci.contains("-e bridges/python"),
            ".ci/run installs the bridge package"
        );
    }

    #[test]
    fn a_missing_interpreter_fails_with_instructions() {
        let err = given(OsString::from("/nonexistent/python3")).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("PILCO_PYTHON=/nonexistent/python3 is not usable"),
            "{text}"
        );
        assert!(
            text.contains("pip install mcap==1.6.0 jsonschema==4.26.0 eclipse-zenoh==1.10.2"),
            "{text}"
        );
    }
}
