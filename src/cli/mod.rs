//! The command line: one binary, subcommands (`docs/trackfuse.1.md`).

pub mod calibrate;
pub mod calibrate_drive;
pub mod calibrate_drive_report;
pub mod calibrate_output;
pub mod calibrate_report;
pub mod calibrate_session;
pub mod check_config;
pub mod decode;
pub mod listen;
pub mod replay;
pub mod run;
pub mod session_sim;
pub mod simulate;
pub mod status;

use crate::config::Bounds;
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
    /// C_t^b and C_g^n from a calibration session (the paper's method or joint least squares), or C_g^n from a drive (--method drive).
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

/// Refuses (exit 2) to write an output over an input or over another
/// output: the same file by device and inode, whatever the paths say (a
/// symbolic link, `./A.csv` against `A.csv`, a hard link), or, for outputs
/// that do not exist yet, the same resolved path. `--output A.csv` would
/// otherwise truncate the recording before a byte of it was read.
pub fn refuse_overwriting(
    outputs: &[(&str, &std::path::Path)],
    inputs: &[(&str, &std::path::Path)],
) -> Result<(), CliError> {
    use std::os::unix::fs::MetadataExt as _;
    #[derive(PartialEq)]
    enum FileId {
        Inode(u64, u64),
        Path(std::path::PathBuf),
    }
    let id = |p: &std::path::Path| match std::fs::metadata(p) {
        Ok(m) => Some(FileId::Inode(m.dev(), m.ino())),
        // Not there yet: its directory resolved, and its name.
        Err(_) => {
            let dir = match p.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => std::path::Path::new("."),
            };
            let name = p.file_name()?;
            Some(FileId::Path(std::fs::canonicalize(dir).ok()?.join(name)))
        }
    };
    for (i, (flag, path)) in outputs.iter().enumerate() {
        let Some(out) = id(path) else {
            continue;
        };
        let others = inputs.iter().chain(&outputs[..i]);
        if let Some((other_flag, other)) = others
            .into_iter()
            .find(|(_, p)| id(p).as_ref() == Some(&out))
        {
            return Err(CliError::Usage(format!(
                "{flag} {} is the same file as {other_flag} {}: writing it would destroy that; choose another path",
                path.display(),
                other.display()
            )));
        }
    }
    Ok(())
}

/// A `value_parser` for a number flag with a documented range: a value
/// that is not a number, or outside the range, is a usage error (exit 2)
/// that gives the range.
pub fn number_in(
    bounds: Bounds,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |text: &str| {
        let x: f64 = text
            .trim()
            .parse()
            .map_err(|_| format!("not a number; expected {}", bounds.describe()))?;
        if bounds.contains(x) {
            Ok(x)
        } else {
            Err(format!("out of range; expected {}", bounds.describe()))
        }
    }
}

/// A `value_parser` for a whole-number flag from `min` to `max`.
pub fn count_in(
    min: usize,
    max: usize,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    move |text: &str| match text.trim().parse::<usize>() {
        Ok(n) if (min..=max).contains(&n) => Ok(n),
        Ok(_) => Err(format!(
            "out of range; expected an integer in [{min}, {max}]"
        )),
        Err(_) => Err(format!(
            "not a whole number; expected an integer in [{min}, {max}]"
        )),
    }
}
