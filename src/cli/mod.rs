//! The command line: one binary, subcommands (INTERFACES.md section 1).

pub mod calibrate;
pub mod calibrate_report;
pub mod check_config;
pub mod decode;
pub mod listen;
pub mod replay;
pub mod run;
pub mod session_sim;
pub mod simulate;
pub mod status;

use crate::error::CliError;
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "trackfuse",
    version,
    about = "Fused laser-tracker / AHRS positioning for indoor vehicles"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The daemon: live tracker (TCP) and AHRS (serial) in, UDP pose telegrams out.
    Run(run::RunArgs),
    /// Offline fusion of recorded AHRS and tracker samples (deterministic).
    Replay(replay::ReplayArgs),
    /// Validate a config: exit 0, or print every error with line and column and exit 2.
    CheckConfig(check_config::CheckConfigArgs),
    /// C_t^b and C_g^n from a calibration session (the paper's method or joint least squares).
    Calibrate(calibrate::CalibrateArgs),
    /// Subscribe to a daemon and print its pose telegrams as JSON lines.
    Listen(listen::ListenArgs),
    /// Decode a raw device capture (AHRS or tracker bytes) into A.csv or T.csv rows on stdout.
    Decode(decode::DecodeArgs),
    /// Simulated recordings with known truth (A.csv, T.csv, truth.csv, config.toml), or with --serve simulated devices in real time.
    Simulate(simulate::SimulateArgs),
    /// A simulated calibration session (SESSION.csv and its truth), to rehearse `calibrate`.
    SimulateSession(session_sim::SessionSimArgs),
    /// Fetch a running daemon's metrics from its health endpoint and print a summary (or --raw).
    Status(status::StatusArgs),
}

/// Runs the command line and returns the process exit code.
pub fn main() -> i32 {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() => {
            // Plain text, and what it quotes from the command line escaped
            // (clap would print a value's control characters raw).
            let text = e.render().to_string();
            let lines: Vec<_> = text.lines().map(crate::error::escape_controls).collect();
            eprintln!("{}", lines.join("\n"));
            return 2;
        }
        Err(e) => {
            // --help, --version.
            let _ = e.print();
            return 0;
        }
    };
    match run(cli.command) {
        Ok(()) => 0,
        Err(e) => {
            match &e {
                // Each line already starts with FILE:LINE:COL, as compilers
                // do, and has what it echoes escaped.
                CliError::Input(_) => eprintln!("{e}"),
                // A path or a value from the command line, escaped too.
                _ => eprintln!(
                    "trackfuse: {}",
                    crate::error::escape_controls(&format!("{e:#}"))
                ),
            }
            e.exit_code()
        }
    }
}

pub fn run(command: Command) -> Result<(), CliError> {
    match command {
        Command::Run(args) => run::run(&args),
        Command::Replay(args) => replay::run(&args),
        Command::CheckConfig(args) => check_config::run(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Listen(args) => listen::run(&args),
        Command::Decode(args) => decode::run(&args),
        Command::Simulate(args) => simulate::run(&args),
        Command::SimulateSession(args) => session_sim::run_session_sim(&args),
        Command::Status(args) => status::run(&args),
    }
}

/// Prints to stdout without panicking when the reader has gone away
/// (`trackfuse replay ... | head`): a closed pipe is not a failure of the
/// command, any other write error is.
pub fn print_stdout(text: &str) -> Result<(), CliError> {
    use std::io::Write as _;
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(CliError::Runtime(
            anyhow::anyhow!("cannot write to stdout: {e}"),
        )),
        _ => Ok(()),
    }
}
