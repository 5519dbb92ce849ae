//! `trackfuse check-config FILE`.

use crate::config::line_column;
use crate::error::CliError;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct CheckConfigArgs {
    /// The config file to validate.
    pub file: PathBuf,
}

pub fn run(args: &CheckConfigArgs) -> Result<(), CliError> {
    let config = crate::config::load(&args.file).map_err(CliError::Input)?;
    for w in warnings(&config, &args.file) {
        eprintln!("warning: {w}");
    }
    super::print_stdout(&format!("{}: ok\n", args.file.display()))
}

/// What is valid but unwise, each as `FILE:LINE:COLUMN: key: why`.
fn warnings(config: &crate::config::Config, file: &Path) -> Vec<String> {
    let mut out = Vec::new();
    if let Some(m) = &config.mqtt
        && crate::service::mqtt::password_in_clear(m)
    {
        let (line, column) = std::fs::read_to_string(file)
            .ok()
            .and_then(|text| password_file_position(&text).map(|p| line_column(&text, p)))
            .unwrap_or((0, 0));
        out.push(format!(
            "{}:{line}:{column}: mqtt.password_file: the password goes to the broker in clear (no mqtt.tls_ca): anyone on the network path can read it; add mqtt.tls_ca for TLS",
            file.display()
        ));
    }
    out
}

/// Byte offset of `mqtt.password_file`'s value in `text`.
fn password_file_position(text: &str) -> Option<usize> {
    #[derive(serde::Deserialize)]
    struct File {
        mqtt: Option<Mqtt>,
    }
    #[derive(serde::Deserialize)]
    struct Mqtt {
        password_file: Option<toml::Spanned<String>>,
    }
    let file: File = toml::from_str(text).ok()?;
    file.mqtt?.password_file.map(|s| s.span().start)
}
