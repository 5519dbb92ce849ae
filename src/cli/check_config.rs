//! `trackfuse check-config FILE`.

use crate::error::CliError;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CheckConfigArgs {
    /// The config file to validate.
    pub file: PathBuf,
}

pub fn run(args: &CheckConfigArgs) -> Result<(), CliError> {
    crate::config::load(&args.file).map_err(CliError::Input)?;
    super::print_stdout(&format!("{}: ok\n", args.file.display()))
}
