//! `trackfuse simulate --scenario NAME --out DIR`: a simulated recording
//! with known truth, ready for `trackfuse replay`.

use crate::error::CliError;
use crate::files::{AhrsWriter, TrackerWriter, TruthRow, TruthWriter};
use crate::sim::scenario::{SCENARIOS, Scenario};
use anyhow::Context;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Scenario name (see --list).
    #[arg(long, required_unless_present = "list")]
    pub scenario: Option<String>,
    /// Output directory: A.csv, T.csv, truth.csv and config.toml are written there.
    #[arg(long, required_unless_present = "list")]
    pub out: Option<PathBuf>,
    /// Seed of the simulated noise (same seed, same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// List the scenarios and exit.
    #[arg(long)]
    pub list: bool,
}

pub fn run(args: &SimulateArgs) -> Result<(), CliError> {
    if args.list {
        let list: String = SCENARIOS
            .iter()
            .map(|(name, about)| format!("{name:10} {about}\n"))
            .collect();
        return super::print_stdout(&list);
    }
    let (Some(name), Some(out)) = (&args.scenario, &args.out) else {
        return Err(CliError::Usage("--scenario and --out are required".into()));
    };
    let scenario = Scenario::by_name(name, args.seed).ok_or_else(|| {
        let names: Vec<&str> = SCENARIOS.iter().map(|(n, _)| *n).collect();
        CliError::Usage(format!(
            "unknown scenario {name:?}; expected one of {}",
            names.join(", ")
        ))
    })?;
    write_scenario(&scenario, out)?;
    super::print_stdout(&format!(
        "wrote {0} ({1} s of scenario {2:?}, seed {3}): A.csv, T.csv, truth.csv, config.toml\n\
         replay it: trackfuse replay --config {0}/config.toml --ahrs {0}/A.csv --tracker {0}/T.csv \
         --truth {0}/truth.csv --output {0}/OUT.csv --plot {0}/plot.svg\n",
        out.display(),
        scenario.duration_s,
        scenario.name,
        scenario.seed
    ))
}

/// A file that starts with a `#` provenance line (the readers skip it).
fn create(path: &Path, provenance: &str) -> anyhow::Result<BufWriter<File>> {
    let mut w = BufWriter::new(
        File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    writeln!(w, "{provenance}")?;
    Ok(w)
}

/// Writes the scenario's recording, truth and config into `dir`.
pub fn write_scenario(scenario: &Scenario, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let sim = scenario.run();
    let header = format!(
        "# simulated by trackfuse {} (scenario {}, seed {})",
        env!("CARGO_PKG_VERSION"),
        scenario.name,
        scenario.seed
    );
    let mut a = AhrsWriter::new(create(&dir.join("A.csv"), &header)?)?;
    for s in &sim.ahrs {
        a.write(s)?;
    }
    a.finish()?;
    let mut t = TrackerWriter::new(create(&dir.join("T.csv"), &header)?)?;
    for r in &sim.tracker {
        t.write(r)?;
    }
    t.finish()?;
    let mut w = TruthWriter::new(create(&dir.join("truth.csv"), &header)?)?;
    for (s, tr) in sim.ahrs.iter().zip(&sim.truth) {
        w.write(&TruthRow {
            t: s.t,
            position: tr.reflector_n,
            velocity: tr.reflector_v_n,
            attitude: tr.attitude,
            occluded: tr.occluded,
        })?;
    }
    w.finish()?;
    std::fs::write(dir.join("config.toml"), scenario.config_toml())
        .with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    Ok(())
}
