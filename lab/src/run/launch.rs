//! Starting a run's processes: their command lines, spawning them (the
//! recorder first, see `recording.rs`) and waiting for every node's
//! liveliness token.

use super::{
    bin_dir, recording, shutdown_signal, LabError, Resolved, Run, RunOptions, LAB, LEARNER, RUNNER,
};
use crate::children::{describe, ChildSpec, Children};
use bus::{wait_for_alive, BusError, NodeName, RunNodes};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The plant's node name: `--plant-node`, else the plant's resolution's.
pub fn plant_node<'a>(run: &Run<'a>) -> &'a str {
    plant_node_of(run.opts, run.resolved)
}

/// [`plant_node`] of these options and resolution.
fn plant_node_of<'a>(opts: &'a RunOptions, resolved: &'a Resolved) -> &'a str {
    opts.plant_node
        .as_ref()
        .map_or(resolved.plant.node(), NodeName::as_str)
}

/// `--plant-node <plant>`: whom a receiver of states and rollouts (runner,
/// learner, recorder) accepts them from when sender checks are on.
pub fn plant_node_args(run: &Run<'_>) -> [OsString; 2] {
    ["--plant-node".into(), plant_node(run).into()]
}

/// The run's nodes by role (whose writes secure mode's router allows).
pub fn run_nodes(opts: &RunOptions, resolved: &Resolved) -> Result<RunNodes, BusError> {
    let n = NodeName::new;
    Ok(RunNodes {
        learner: n(LEARNER)?,
        plant: n(plant_node_of(opts, resolved))?,
        runner: n(RUNNER)?,
        recorder: n(recording::RECORDER)?,
        lab: n(LAB)?,
    })
}

/// The order children are stopped in: the recorder last, so its file
/// holds everything the others said.
pub fn stop_order<'a>(run: &Run<'a>) -> [&'a str; 4] {
    [RUNNER, plant_node(run), LEARNER, recording::RECORDER]
}

/// `--format json` for a child when the run speaks JSON (`lab run --format json`).
fn format_args(run: &Run<'_>, args: &mut Vec<OsString>) {
    if run.opts.encoding == bus::WireFormat::Json {
        args.extend(["--format".into(), "json".into()]);
    }
}

/// The flags every child gets: the run, client mode, where to connect, its
/// node name and, in secure mode, the key directory.
fn common_args(run: &Run<'_>, name: &str) -> Vec<OsString> {
    let mut args: Vec<OsString> = vec![
        "--run".into(),
        run.keys.run().as_str().into(),
        "--mode".into(),
        "client".into(),
    ];
    for c in run.connect {
        args.push("--connect".into());
        args.push(c.into());
    }
    args.push("--node".into());
    args.push(name.into());
    if let Some(dir) = &run.opts.secure {
        args.push("--secure".into());
        args.push(dir.into());
    }
    args
}

/// One child to start: node name, program, arguments.
struct Launch {
    node: String,
    program: PathBuf,
    args: Vec<OsString>,
}

/// The plant, the runner and the learner, in the order they are started.
fn launches(run: &Run<'_>, bins: &Path) -> Vec<Launch> {
    let (opts, resolved) = (run.opts, run.resolved);
    let exp = &resolved.experiment;
    let plant_node = plant_node(run);

    let mut plant = common_args(run, plant_node);
    plant.extend(["--config".into(), run.plant_path.as_os_str().to_owned()]);
    if opts.realtime {
        plant.push("--realtime".into());
    }
    format_args(run, &mut plant);
    let mut runner = common_args(run, RUNNER);
    runner.extend(plant_node_args(run));
    runner.extend([
        "--state-dim".into(),
        exp.state_dim().to_string().into(),
        "--action-dim".into(),
        exp.action_dim().to_string().into(),
    ]);
    format_args(run, &mut runner);
    let learner = learner_args(run, learner_start(run));
    let plant_program = resolved
        .plant
        .program()
        .map_or_else(|| bins.join(resolved.plant.binary()), Path::to_path_buf);
    vec![
        Launch {
            node: plant_node.to_owned(),
            program: plant_program,
            args: plant,
        },
        Launch {
            node: RUNNER.to_owned(),
            program: bins.join("policy-runner"),
            args: runner,
        },
        Launch {
            node: LEARNER.to_owned(),
            program: bins.join("learner"),
            args: learner,
        },
    ]
}

/// The learner's arguments, then `start`'s (how it starts: fresh, a resume,
/// `--from`).
fn learner_args(run: &Run<'_>, start: Vec<OsString>) -> Vec<OsString> {
    let opts = run.opts;
    let plant_node = plant_node(run);
    let mut learner = common_args(run, LEARNER);
    learner.extend([
        "--experiment".into(),
        run.config_path.as_os_str().to_owned(),
        "--plant-node".into(),
        plant_node.into(),
        "--runner-node".into(),
        RUNNER.into(),
        "--wait-for".into(),
        LAB.into(),
        // The learner waits for the nodes as long as lab does (its own
        // default, 30 s, would give up first).
        "--alive-timeout-secs".into(),
        opts.alive_timeout.as_secs().max(1).to_string().into(),
    ]);
    format_args(run, &mut learner);
    if let Some(t) = opts.episode_timeout {
        learner.extend([
            "--episode-timeout-secs".into(),
            t.as_secs().max(1).to_string().into(),
        ]);
    }
    for node in &opts.wait_for {
        learner.extend(["--wait-for".into(), node.into()]);
    }
    learner.extend(start);
    learner
}

/// How the run's first learner starts: resuming the log `lab run --resume`
/// set aside, from another run (`--from`), or fresh.
fn learner_start(run: &Run<'_>) -> Vec<OsString> {
    let previous = run.resume.map(|r| r.previous_log.as_path());
    let mut start = recording::learner_args(previous, run.opts.resume_exact);
    if let Some(from) = &run.opts.from {
        start.extend([
            "--from".into(),
            from.join(recording::LOG_FILE).into_os_string(),
        ]);
    }
    start
}

/// The arguments of a learner restarted mid-run (`run/supervise.rs`): it
/// resumes from the run's own log as the recorder is writing it (read up
/// to its cut, as `--resume` reads a log), requesting under wire numbers
/// from `first_wire` on.
pub fn restarted_learner_args(run: &Run<'_>, first_wire: u64) -> Vec<OsString> {
    let log = run.dir.join(recording::LOG_FILE);
    let mut start = recording::learner_args(Some(&log), run.opts.resume_exact);
    start.extend(["--first-wire".into(), first_wire.to_string().into()]);
    learner_args(run, start)
}

/// The children's environment: `lab`'s pid ([`bus::cli::PARENT_PID_ENV`]),
/// so that every node stops cleanly when `lab` dies, whatever kills it; the
/// run secret ([`bus::auth::SECRET_ENV`]) with sender checks; and `RUST_LOG`
/// as given, else `info,zenoh=warn`.
fn child_env(run: &Run<'_>) -> Vec<(String, String)> {
    let mut env = vec![(
        bus::cli::PARENT_PID_ENV.to_owned(),
        std::process::id().to_string(),
    )];
    env.extend(
        run.secret
            .map(|s| (bus::auth::SECRET_ENV.to_owned(), s.to_hex())),
    );
    if std::env::var("RUST_LOG").is_err() {
        env.push(("RUST_LOG".into(), "info,zenoh=warn".into()));
    }
    env
}

/// The run's processes, started.
pub struct Started {
    /// The children `lab` spawned.
    pub children: Children,
    /// Every node the run waits for (spawned or not).
    pub nodes: Vec<NodeName>,
}

/// Starts the recorder (and waits for it), then the plant, the runner and
/// the learner, skipping the `--no-spawn` ones.
pub async fn start(run: &Run<'_>) -> Result<Started, LabError> {
    let opts = run.opts;
    let bins = bin_dir(opts)?;
    let env = child_env(run);
    let mut children = Children::new();
    if opts.record {
        recording::start_recorder(
            &mut children,
            run.session,
            run.keys,
            recording::RecorderStart {
                program: bins.join("recorder"),
                args: {
                    let mut args = common_args(run, recording::RECORDER);
                    args.extend(plant_node_args(run));
                    args
                },
                env: env.clone(),
                dir: run.dir,
                config_path: run.config_path,
                resume: run.resume,
                timeout: opts.alive_timeout,
                spawn: !opts.no_spawn.iter().any(|n| n == recording::RECORDER),
                realtime: opts.realtime,
                from_run: super::from_run(opts),
            },
        )
        .await?;
    }
    let mut nodes = Vec::new();
    for launch in launches(run, &bins) {
        nodes.push(NodeName::new(&launch.node).map_err(BusError::from)?);
        if opts.no_spawn.contains(&launch.node) {
            continue;
        }
        children
            .spawn(ChildSpec {
                log: run.dir.join("logs").join(format!("{}.log", launch.node)),
                name: launch.node,
                program: launch.program,
                args: launch.args,
                env: env.clone(),
            })
            .await?;
    }
    for node in &opts.wait_for {
        nodes.push(NodeName::new(node).map_err(BusError::from)?);
    }
    Ok(Started { children, nodes })
}

/// A child that ended early, with its status and last log lines.
pub fn failed(
    children: &Children,
    name: &str,
    status: Option<std::process::ExitStatus>,
) -> LabError {
    LabError::ChildFailed {
        name: name.to_owned(),
        status: describe(status),
        tail: children.tail(name).join("\n"),
    }
}

/// Waits for every node's liveliness token; on a child's early exit, a
/// timeout or Ctrl-C stops the children and says why.
pub async fn wait_alive(run: &Run<'_>, started: &mut Started) -> Result<(), LabError> {
    let Started { children, nodes } = started;
    let alive = tokio::select! {
        r = wait_for_alive(run.session, run.keys, nodes, run.opts.alive_timeout) => r.map_err(|e| match e {
            BusError::NotAlive { missing, waited } => LabError::NotAlive {
                missing: missing.join(", "),
                waited,
                logs: run.dir.join("logs").display().to_string(),
            },
            other => other.into(),
        }),
        exit = children.next_exit() => match exit {
            Some(exit) => Err(failed(children, &exit.name, exit.status)),
            None => Ok(()),
        },
        () = shutdown_signal() => Err(LabError::Interrupted(run.dir.display().to_string())),
    };
    if alive.is_err() {
        children
            .shutdown(&stop_order(run), Duration::from_secs(5))
            .await;
    }
    alive
}
