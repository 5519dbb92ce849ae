//! The systemd unit `deploy/systemd/trackfuse.service`: `systemd-analyze
//! verify` accepts it without a single warning, and `systemd-analyze
//! security --offline=true` rates its exposure at most 1.5
//! (`docs/operations.md`, "systemd").
//!
//! `verify` checks that every Exec*= binary exists, so it runs on a copy
//! whose `/usr/bin/trackfuse` is the binary just built and whose
//! `/etc/trackfuse/trackfuse.toml` is `config/trackfuse.toml`; the copy's
//! commands are then also run, to prove they do what the unit expects
//! (check-config exits 0 on the shipped config). Both commands work in a
//! container without systemd running (`--man=no`, `--offline=true`).

mod support;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use support::scratch;

/// The exposure the unit must stay at or below.
const MAX_EXPOSURE: f64 = 1.5;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn unit_text() -> String {
    std::fs::read_to_string(repo().join("deploy/systemd/trackfuse.service"))
        .expect("deploy/systemd/trackfuse.service is readable")
}

fn systemd_analyze(args: &[&str], dir: &Path) -> Output {
    match Command::new("systemd-analyze")
        .args(args)
        .current_dir(dir)
        .env("SYSTEMD_LOG_COLOR", "0")
        .env("SYSTEMD_PAGER", "")
        .output()
    {
        Ok(o) => o,
        Err(e) => panic!(
            "cannot run systemd-analyze ({e}): install Debian's `systemd` package \
             (apt-get install systemd), which CI has"
        ),
    }
}

/// The unit with its paths pointing at the built binary and a real config.
fn local_unit() -> String {
    let config = repo().join("config/trackfuse.toml");
    unit_text()
        .replace("/usr/bin/trackfuse", env!("CARGO_BIN_EXE_trackfuse"))
        .replace("/etc/trackfuse/trackfuse.toml", config.to_str().unwrap())
}

/// The values of `key=` lines (comments skipped).
fn values<'a>(unit: &'a str, key: &str) -> Vec<&'a str> {
    unit.lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| l.strip_prefix(key)?.strip_prefix('='))
        .collect()
}

#[test]
fn verify_accepts_the_unit_without_warnings() {
    let dir = scratch("verify");
    std::fs::write(dir.join("trackfuse.service"), local_unit()).unwrap();
    let out = systemd_analyze(&["verify", "--man=no", "./trackfuse.service"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "systemd-analyze verify failed:\n{stderr}"
    );
    // verify only warns about unknown keys and bad values and still exits
    // 0: a clean unit prints nothing.
    assert!(
        stderr.trim().is_empty(),
        "systemd-analyze verify warns:\n{stderr}"
    );

    // The check must be able to fail: an unknown key is reported.
    std::fs::write(
        dir.join("trackfuse.service"),
        local_unit().replace("[Service]\n", "[Service]\nNoSuchSetting=1\n"),
    )
    .unwrap();
    let out = systemd_analyze(&["verify", "--man=no", "./trackfuse.service"], &dir);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("NoSuchSetting"),
        "verify did not notice an unknown key: {out:?}"
    );
}

#[test]
fn the_units_commands_run_and_say_what_systemd_expects() {
    let unit = local_unit();
    let exec = |key: &str| -> Vec<Vec<String>> {
        values(&unit, key)
            .iter()
            .map(|v| v.split_whitespace().map(str::to_string).collect())
            .collect()
    };
    // ExecStartPre and the first ExecReload validate the config: exit 0
    // on the shipped one, 2 (RestartPreventExitStatus) on a broken one.
    let checks: Vec<_> = exec("ExecStartPre")
        .into_iter()
        .chain(exec("ExecReload").into_iter().take(1))
        .collect();
    assert_eq!(checks.len(), 2, "{checks:?}");
    for argv in &checks {
        assert_eq!(argv[1], "check-config", "{argv:?}");
        let out = Command::new(&argv[0]).args(&argv[1..]).output().unwrap();
        assert!(out.status.success(), "{argv:?}: {out:?}");
    }
    let dir = scratch("broken");
    let broken = dir.join("trackfuse.toml");
    std::fs::write(&broken, "[site]\nlatitude_deg = 123.0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(["check-config"])
        .arg(&broken)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert_eq!(values(&unit, "RestartPreventExitStatus"), ["2"]);
    // Then SIGHUP to the main process; the daemon runs the config file.
    assert_eq!(exec("ExecReload")[1], ["/bin/kill", "-HUP", "$MAINPID"]);
    let start = &exec("ExecStart")[0];
    assert_eq!(start[1..3], ["run", "--config"]);
    assert_eq!(start[3], checks[0][2], "start and check read the same file");
    assert_eq!(values(&unit, "Type"), ["notify"]);
    assert!(!values(&unit, "WatchdogSec").is_empty());
}

#[test]
fn security_exposure_is_at_most_1_5() {
    let dir = scratch("security");
    std::fs::write(dir.join("trackfuse.service"), unit_text()).unwrap();
    let out = systemd_analyze(
        &[
            "security",
            "--offline=true",
            "--no-pager",
            "./trackfuse.service",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no overall exposure in:\n{stdout}\n{out:?}"));
    let exposure: f64 = line
        .rsplit(':')
        .next()
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("cannot read the exposure in {line:?}"));
    println!("systemd-analyze security --offline=true: {}", line.trim());
    assert!(
        exposure <= MAX_EXPOSURE,
        "exposure {exposure} > {MAX_EXPOSURE}:\n{stdout}"
    );
    // The measurement must be able to fail: without the sandboxing the
    // same tool rates the unit far worse.
    let bare: String = unit_text()
        .lines()
        .filter(|l| {
            !l.starts_with("Protect")
                && !l.starts_with("Private")
                && !l.starts_with("SystemCall")
                && !l.starts_with("Restrict")
                && !l.starts_with("Capability")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(dir.join("trackfuse.service"), bare).unwrap();
    let out = systemd_analyze(
        &[
            "security",
            "--offline=true",
            "--no-pager",
            "./trackfuse.service",
        ],
        &dir,
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let worse: f64 = stdout
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .and_then(|l| {
            l.rsplit(':')
                .next()?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .expect("an exposure for the bare unit");
    assert!(worse > exposure + 3.0, "bare unit {worse} vs {exposure}");
}

#[test]
fn a_crash_loop_never_leaves_the_service_failed_and_resources_are_capped() {
    let unit = unit_text();
    let one = |key: &str| -> &str {
        let v = values(&unit, key);
        assert_eq!(v.len(), 1, "{key}: {v:?}");
        v[0]
    };
    let secs = |v: &str| -> f64 { v.trim_end_matches('s').parse().unwrap() };
    let interval = secs(one("StartLimitIntervalSec"));
    let burst: f64 = one("StartLimitBurst").parse().unwrap();
    let restart = secs(one("RestartSec"));
    assert_eq!(one("Restart"), "always");
    // At most one start per RestartSec: fewer starts in any interval than
    // the burst that would mark the unit failed.
    let most_starts = (interval / restart).ceil() + 1.0;
    println!("at most {most_starts} starts in {interval} s, burst {burst}");
    assert!(most_starts < burst, "{most_starts} starts vs burst {burst}");
    assert!(one("MemoryMax").ends_with('M'));
    assert!(one("TasksMax").parse::<u32>().unwrap() >= 16);
}
