//! Asking a plant's program: its `resolve` subcommand before a run, its
//! `plot` subcommand after every episode ([`plant_spec::contract`]). `lab`
//! knows no plant; any program that answers these is one.
//!
//! A bare `plant.binary` is looked for next to `lab` (`--bin-dir`), then
//! on `PATH`; one with a `/` is a path (relative to the current directory).

use crate::resolve::{plant_node, PlantResolution, PlantResolver, ResolveError, ResolvedPlant};
use learner::Experiment;
use plant_spec::ResolveOutput;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How long a plant may take to resolve its settings.
pub const RESOLVE_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a plant may take to plot an episode.
pub const PLOT_TIMEOUT: Duration = Duration::from_secs(60);

/// Where the program of `binary` is: `bin_dir/<binary>` or on `PATH` for a
/// bare name, the path itself otherwise (made absolute).
pub fn find_program(binary: &str, bin_dir: &Path) -> Result<PathBuf, ResolveError> {
    let not_found = |tried: Vec<String>| ResolveError::NoProgram {
        binary: binary.to_owned(),
        tried,
    };
    if binary.contains('/') {
        let path = Path::new(binary);
        return if path.is_file() {
            std::path::absolute(path).map_err(|e| ResolveError::Plant {
                binary: binary.to_owned(),
                reason: format!("locating {}: {e}", path.display()),
            })
        } else {
            Err(not_found(vec![path.display().to_string()]))
        };
    }
    let next_to_lab = bin_dir.join(binary);
    if next_to_lab.is_file() {
        return Ok(next_to_lab);
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let candidate = dir.join(binary);
            if is_executable(&candidate) {
                return Ok(candidate);
            }
        }
    }
    Err(not_found(vec![
        next_to_lab.display().to_string(),
        format!("{binary} on PATH"),
    ]))
}

fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// What a finished program printed.
#[derive(Debug)]
struct Captured {
    status: ExitStatus,
    stdout: String,
    stderr: String,
}

/// Runs `cmd` with `stdin` as its input, for at most `timeout` (then it is
/// killed), capturing its output.
fn run_captured(mut cmd: Command, stdin: Vec<u8>, timeout: Duration) -> Result<Captured, String> {
    cmd.stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| format!("starting it: {e}"))?;
    let writer = child.stdin.take().map(|mut pipe| {
        std::thread::spawn(move || {
            // A program that does not read its input closes the pipe early.
            let _ = pipe.write_all(&stdin);
        })
    });
    let reader = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut text = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut text);
            }
            String::from_utf8_lossy(&text).into_owned()
        })
    };
    let out = reader(
        child
            .stdout
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let err = reader(
        child
            .stderr
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let start = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) if start.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("no answer within {timeout:?}; killed"));
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => return Err(format!("waiting for it: {e}")),
        }
    };
    if let Some(w) = writer {
        let _ = w.join();
    }
    let stdout = out.join().unwrap_or_default();
    let stderr = err.join().unwrap_or_default();
    Ok(Captured {
        status,
        stdout,
        stderr,
    })
}

/// A temporary file removed on drop.
struct TempFile(PathBuf);

impl TempFile {
    fn write(text: &str) -> std::io::Result<Self> {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let path = std::env::temp_dir().join(format!(
            "lab-experiment-{}-{}.toml",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::write(&path, text)?;
        Ok(Self(path))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn last_lines(text: &str, n: usize) -> String {
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Resolves plants with their programs' `resolve` subcommand.
#[derive(Debug, Clone)]
pub struct PlantBinaries {
    bin_dir: PathBuf,
    not_spawned: Vec<String>,
}

impl PlantBinaries {
    /// Programs next to `lab` in `bin_dir` (or on `PATH`). A plant whose
    /// node is in `not_spawned` (`--no-spawn`) runs elsewhere: if its
    /// program is not here, its settings are taken as they are (with a
    /// warning) instead of refusing the run.
    pub fn new(bin_dir: PathBuf, not_spawned: Vec<String>) -> Self {
        Self {
            bin_dir,
            not_spawned,
        }
    }
}

impl PlantResolver for PlantBinaries {
    fn resolve_plant(&self, experiment: &Experiment) -> Result<PlantResolution, ResolveError> {
        let binary = experiment.plant.binary.as_str();
        let program = match find_program(binary, &self.bin_dir) {
            Ok(p) => p,
            Err(e @ ResolveError::NoProgram { .. }) => {
                let node = plant_node(binary)?;
                if self.not_spawned.contains(&node) {
                    tracing::warn!(
                        plant = binary,
                        reason = %e,
                        "the plant runs elsewhere and its program is not here: its settings are not checked"
                    );
                    return Ok((ResolveOutput::new(experiment.plant.settings.clone()), None));
                }
                return Err(e);
            }
            Err(e) => return Err(e),
        };
        let plant_err = |reason: String| ResolveError::Plant {
            binary: binary.to_owned(),
            reason,
        };
        let text = experiment.to_toml_string()?;
        let file = TempFile::write(&text)
            .map_err(|e| plant_err(format!("writing the experiment for it: {e}")))?;
        let mut cmd = Command::new(&program);
        cmd.arg(plant_spec::RESOLVE)
            .arg("--experiment")
            .arg(&file.0);
        let done = run_captured(cmd, Vec::new(), RESOLVE_TIMEOUT).map_err(|e| {
            plant_err(format!(
                "`{} {}`: {e}",
                program.display(),
                plant_spec::RESOLVE
            ))
        })?;
        if !done.status.success() {
            let message = last_lines(&done.stderr, 20);
            return Err(ResolveError::Refused {
                binary: binary.to_owned(),
                status: done.status.to_string(),
                message: if message.is_empty() {
                    "(nothing on stderr)".to_owned()
                } else {
                    message
                },
            });
        }
        let answer = ResolveOutput::from_toml_str(&done.stdout).map_err(|e| {
            plant_err(format!(
                "`{} {}` printed no resolution (plant_spec::ResolveOutput): {e}",
                program.display(),
                plant_spec::RESOLVE
            ))
        })?;
        Ok((answer, Some(program)))
    }
}

/// Has the plant draw episode `index` (its `plot` subcommand) into
/// `<run dir>/paths`, from `states`; `Ok(false)` if the plant has no plots
/// or no program here. The plant reads its settings from `plant_toml`.
pub fn plot_episode(
    run_dir: &Path,
    plant: &ResolvedPlant,
    plant_toml: &Path,
    index: u32,
    states: &[Vec<f64>],
) -> Result<bool, String> {
    let (true, Some(program)) = (plant.plots(), plant.program()) else {
        return Ok(false);
    };
    let rollouts = [plant_spec::PlotRollout {
        states: states.to_vec(),
    }];
    let input = serde_json::to_vec(&rollouts).map_err(|e| e.to_string())?;
    let mut cmd = Command::new(program);
    cmd.arg(plant_spec::PLOT)
        .arg("--config")
        .arg(plant_toml)
        .args(["--rollouts", "-", "--out"])
        .arg(run_dir.join("paths"))
        .arg("--first-index")
        .arg(index.to_string());
    let done = run_captured(cmd, input, PLOT_TIMEOUT)?;
    if done.status.success() {
        Ok(true)
    } else {
        Err(format!(
            "`{} {}` exited {}: {}",
            program.display(),
            plant_spec::PLOT,
            done.status,
            last_lines(&done.stderr, 5)
        ))
    }
}

/// Plots started by [`plot_episode_in_background`] and not yet waited for.
static PLOTS: std::sync::Mutex<Vec<std::thread::JoinHandle<()>>> =
    std::sync::Mutex::new(Vec::new());

/// [`plot_episode`] beside the caller (a plot takes the plant's program a
/// moment; the run's loop must keep reading the bus), its outcome logged,
/// never fatal. [`wait_for_plots`] waits for every one started.
pub fn plot_episode_in_background(
    run_dir: &Path,
    plant: &ResolvedPlant,
    plant_toml: &Path,
    index: u32,
    states: &[Vec<f64>],
) {
    if !(plant.plots() && plant.program().is_some()) {
        return;
    }
    let (run_dir, plant, plant_toml, states) = (
        run_dir.to_owned(),
        plant.clone(),
        plant_toml.to_owned(),
        states.to_vec(),
    );
    let handle = std::thread::spawn(move || {
        match plot_episode(&run_dir, &plant, &plant_toml, index, &states) {
            Ok(_) => tracing::debug!(episode = index, "episode plotted"),
            Err(err) => tracing::warn!(episode = index, reason = %err, "no episode plot"),
        }
    });
    if let Ok(mut plots) = PLOTS.lock() {
        plots.retain(|h| !h.is_finished());
        plots.push(handle);
    }
}

/// Waits for the plots started by [`plot_episode_in_background`] (each
/// bounded by [`PLOT_TIMEOUT`]).
pub fn wait_for_plots() {
    let plots = match PLOTS.lock() {
        Ok(mut plots) => std::mem::take(&mut *plots),
        Err(_) => return,
    };
    for h in plots {
        let _ = h.join();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::resolve::{resolve, Overrides};
    use std::os::unix::fs::PermissionsExt;

    /// A plant program in a shell script, as a bridge author might write
    /// one: `resolve` checks `kd`, prints the settings with a default
    /// added; `plot` writes what it read.
    const SCRIPT: &str = r#"#!/bin/sh
case "$1" in
resolve)
    exp="$3"
    if grep -q '^kd = -' "$exp"; then
        echo "fake-plant: error: experiment field \`plant.kd\`: must be non-negative" >&2
        exit 1
    fi
    if grep -q '^garbage' "$exp"; then
        echo "not toml ["
        exit 0
    fi
    echo "plots = true"
    echo "[settings]"
    echo "kd = 3.5"
    echo "ks = 1.5"
    ;;
plot)
    out="$7"; first="$9"
    mkdir -p "$out"
    cat > "$out/episode-$first.json"
    cp "$3" "$out/config-$first.toml"
    ;;
*)
    exit 64
    ;;
esac
"#;

    const EXP: &str = r#"
name = "fake"
seed = 1
[plant]
binary = "fake-plant"
kd = 3.5
[protocol]
random_episodes = 1
learn_episodes = 1
horizon = 3
[task]
action_max = [1.0]
start_mean = [0.0]
start_std = [0.1]
[cost]
target = [1.0]
weights = [1.0]
"#;

    fn bin_dir() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let script = dir.path().join("fake-plant");
        std::fs::write(&script, SCRIPT).unwrap();
        std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
        dir
    }

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("exp.toml");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_plant_program_resolves_its_settings_and_plots() {
        let bins = bin_dir();
        let plants = PlantBinaries::new(bins.path().to_owned(), Vec::new());
        let exp = write(bins.path(), EXP);
        let r = resolve(&exp, &Overrides::default(), &plants).unwrap();
        assert_eq!(
            r.plant.program(),
            Some(bins.path().join("fake-plant").as_path())
        );
        assert_eq!(r.plant.node(), "fake-plant");
        assert!(r.plant.plots());
        assert_eq!(r.experiment.plant.settings["ks"].as_float(), Some(1.5));
        let text = r.experiment.to_toml_string().unwrap();
        assert!(
            text.contains("binary = \"fake-plant\"") && text.contains("ks = 1.5"),
            "{text}"
        );
        // Plots: the plant gets its settings and the episode's states.
        let run = tempfile::tempdir().unwrap();
        let plant_toml = run.path().join("plant.toml");
        std::fs::write(&plant_toml, r.plant.to_toml_string().unwrap()).unwrap();
        let states = vec![vec![0.5], vec![0.25]];
        assert_eq!(
            plot_episode(run.path(), &r.plant, &plant_toml, 4, &states),
            Ok(true)
        );
        let json = std::fs::read_to_string(run.path().join("paths/episode-4.json")).unwrap();
        assert_eq!(json, r#"[{"states":[[0.5],[0.25]]}]"#);
        let config = std::fs::read_to_string(run.path().join("paths/config-4.toml")).unwrap();
        assert!(config.contains("ks = 1.5"), "{config}");
    }

    #[test]
    fn a_refusal_names_the_field_and_a_missing_program_the_binary() {
        let bins = bin_dir();
        let plants = PlantBinaries::new(bins.path().to_owned(), Vec::new());
        let exp = write(bins.path(), &EXP.replace("kd = 3.5", "kd = -1.0"));
        let err = resolve(&exp, &Overrides::default(), &plants).unwrap_err();
        assert!(matches!(err, ResolveError::Refused { .. }), "{err:?}");
        let err = err.to_string();
        assert!(
            err.contains("plant.kd") && err.contains("fake-plant"),
            "{err}"
        );
        let exp = write(bins.path(), &EXP.replace("kd = 3.5", "garbage = 1"));
        let err = resolve(&exp, &Overrides::default(), &plants)
            .unwrap_err()
            .to_string();
        assert!(err.contains("printed no resolution"), "{err}");
        let exp = write(
            bins.path(),
            &EXP.replace("\"fake-plant\"", "\"no-such-plant\""),
        );
        let err = resolve(&exp, &Overrides::default(), &plants)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("plant.binary") && err.contains("no-such-plant"),
            "{err}"
        );
        // Run elsewhere (--no-spawn): taken as it is.
        let elsewhere = PlantBinaries::new(bins.path().to_owned(), vec!["no-such-plant".into()]);
        let r = resolve(&exp, &Overrides::default(), &elsewhere).unwrap();
        assert_eq!((r.plant.program(), r.plant.plots()), (None, false));
        assert_eq!(r.experiment.plant.settings["kd"].as_float(), Some(3.5));
        // A path is used as it is.
        let path = bins.path().join("fake-plant").display().to_string();
        let exp = write(
            bins.path(),
            &EXP.replace("\"fake-plant\"", &format!("{path:?}")),
        );
        let r = resolve(
            &exp,
            &Overrides::default(),
            &PlantBinaries::new("/nonexistent".into(), Vec::new()),
        )
        .unwrap();
        assert_eq!(
            (r.plant.node(), r.plant.binary()),
            ("fake-plant", path.as_str())
        );
    }
}
