//! Process plumbing every node binary shares: logging, shutdown and the
//! `--format` flag of every program that publishes ([`FormatArg`]).
//!
//! A node started by a supervisor (`lab`) with [`PARENT_PID_ENV`] set
//! follows it: [`shutdown_signal`] asks the kernel for a SIGTERM when the
//! parent dies (`PR_SET_PDEATHSIG`) and resolves at once if the parent is
//! already gone, so whatever kills the supervisor (SIGKILL included), its
//! nodes stop the way a SIGTERM stops them: cleanly, files finished.
//!
//! ```no_run
//! # async fn run() -> Result<(), bus::BusError> { Ok(()) }
//! # #[tokio::main] async fn main() -> Result<(), bus::BusError> {
//! bus::cli::init_tracing();
//! tokio::select! {
//!     r = run() => r?,
//!     r = bus::cli::shutdown_signal() => r?,
//! }
//! # Ok(()) }
//! ```

use crate::codec::WireFormat;
use crate::error::BusError;
use tracing_subscriber::EnvFilter;

/// The `--format` flag of every program that publishes messages (the
/// plants through [`crate::PlantArgs`], `policy-runner`, `learner`, and
/// `lab`, which hands it to the processes it starts):
/// `#[command(flatten)]` it. The recorder publishes nothing of its own
/// (`recorder replay` republishes the recorded bytes as they were).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::Args)]
pub struct FormatArg {
    /// Wire format of the messages published: bincode, or json for a
    /// bridge or tool that reads no bincode (every receiver accepts both).
    // `--encoding`: lab's earlier name of the flag.
    #[arg(long, alias = "encoding", value_enum, default_value_t = WireFormat::Bincode)]
    pub format: WireFormat,
}

/// Filter used when `RUST_LOG` is unset or unparsable: quiet.
pub const DEFAULT_LOG_FILTER: &str = "warn";

/// Installs the global `tracing` subscriber: formatted logs on stderr
/// (coloured only when stderr is a terminal), filtered by `RUST_LOG`
/// (e.g. `RUST_LOG=info,bus=debug`), [`DEFAULT_LOG_FILTER`] otherwise.
///
/// An unparsable `RUST_LOG` is reported as a warning and the default is
/// used. Calling it again (or after another subscriber was installed) does
/// nothing.
pub fn init_tracing() {
    init_tracing_or(DEFAULT_LOG_FILTER);
}

/// [`init_tracing`] with another filter for when `RUST_LOG` is unset or
/// unparsable (the recorder's `warn,recorder=info`, say).
///
/// A log line that cannot be written is dropped: a node whose supervisor
/// died has lost its stderr (the pipe's reader is gone), and the
/// subscriber's default, reporting the failed write with `eprintln!`,
/// would panic the thread that logged: a recorder's main thread logging
/// "stopping" on its way to finishing the file, say.
pub fn init_tracing_or(default_filter: &str) {
    let (filter, bad_filter) = match std::env::var(EnvFilter::DEFAULT_ENV) {
        Ok(spec) => match EnvFilter::try_new(&spec) {
            Ok(filter) => (filter, None),
            Err(err) => (EnvFilter::new(default_filter), Some((spec, err))),
        },
        Err(_) => (EnvFilter::new(default_filter), None),
    };
    let installed = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .log_internal_errors(false)
        .try_init()
        .is_ok();
    if let (true, Some((spec, err))) = (installed, bad_filter) {
        tracing::warn!(
            "ignoring {}={spec:?} ({err}); using {default_filter:?}",
            EnvFilter::DEFAULT_ENV
        );
    }
}

/// Writes `text` and a newline to stderr, dropping it if stderr is gone
/// (see [`init_tracing_or`]): what a node prints on its way out, where
/// `eprintln!` would panic after its supervisor died.
pub fn print_stderr(text: impl std::fmt::Display) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{text}");
}

/// Environment variable a supervisor sets to its pid: the node then stops
/// (as on SIGTERM) when that process dies.
pub const PARENT_PID_ENV: &str = "PILCO_PARENT_PID";

/// Whether the supervising parent named by [`PARENT_PID_ENV`] is gone.
///
/// With the variable set, arranges a SIGTERM for this process when its
/// parent dies, then checks that the parent is still the one named (it
/// may have died before the request: the race `PR_SET_PDEATHSIG` leaves
/// open). Call it after a SIGTERM handler is installed. Without the
/// variable: `Ok(false)`, nothing arranged.
///
/// The kernel sends the signal when the *thread* that spawned the process
/// ends; a supervisor spawns from threads that live as long as it does.
pub fn parent_gone() -> Result<bool, BusError> {
    let Ok(value) = std::env::var(PARENT_PID_ENV) else {
        return Ok(false);
    };
    let parent: i32 = value.trim().parse().map_err(|_| BusError::Parent {
        reason: format!("{PARENT_PID_ENV}={value:?} is not a process id"),
    })?;
    nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM).map_err(|e| {
        BusError::Parent {
            reason: format!("asking for a SIGTERM when the parent dies: {e}"),
        }
    })?;
    Ok(nix::unistd::getppid().as_raw() != parent)
}

/// Resolves on the first SIGINT (Ctrl-C) or SIGTERM received after the
/// call, or at once if the supervisor named by [`PARENT_PID_ENV`] is gone
/// (its death is then delivered as a SIGTERM, see [`parent_gone`]); fails
/// only if a signal handler cannot be installed or the variable is bad.
///
/// Both handlers are installed before the first await, so a signal that
/// arrives while the caller's other `select!` branch runs is not lost.
pub async fn shutdown_signal() -> Result<(), BusError> {
    use tokio::signal::unix::{signal, SignalKind};
    let install = |kind: SignalKind, name: &'static str| {
        signal(kind).map_err(|source| BusError::Signal {
            signal: name,
            source,
        })
    };
    let mut int = install(SignalKind::interrupt(), "SIGINT")?;
    let mut term = install(SignalKind::terminate(), "SIGTERM")?;
    if parent_gone()? {
        tracing::info!("the supervising parent is gone, shutting down");
        return Ok(());
    }
    tokio::select! {
        _ = int.recv() => tracing::info!("SIGINT received, shutting down"),
        _ = term.recv() => tracing::info!("SIGTERM received, shutting down"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)] // test code: panics are the assertions
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Plant {
        #[command(flatten)]
        plant: crate::PlantArgs,
    }

    fn parse(args: &[&str]) -> Result<WireFormat, clap::Error> {
        let argv = ["plant", "--run", "r"].iter().chain(args);
        Plant::try_parse_from(argv).map(|p| p.plant.format.format)
    }

    #[test]
    fn every_plant_takes_the_shared_format_flag() {
        assert_eq!(parse(&[]).unwrap(), WireFormat::Bincode);
        assert_eq!(parse(&["--format", "json"]).unwrap(), WireFormat::Json);
        assert_eq!(parse(&["--encoding", "json"]).unwrap(), WireFormat::Json);
        let err = parse(&["--format", "xml"]).unwrap_err().to_string();
        assert!(err.contains("xml") && err.contains("--format"), "{err}");
    }
}
