//! Stopping one thread of the daemon, the way a writer stuck in `write(2)`
//! on a dead disk is stopped: `PTRACE_SEIZE` and `PTRACE_INTERRUPT` on that
//! thread alone (the others run on), `PTRACE_DETACH` to let it go. The test
//! process is the daemon's parent, which ptrace allows without privilege.

use nix::sys::ptrace;
use nix::sys::wait::{WaitPidFlag, waitpid};
use nix::unistd::Pid;

/// Threads held stopped until dropped.
pub struct Frozen {
    tids: Vec<Pid>,
}

/// The ids of `pid`'s threads named `name` (as the kernel keeps it: at
/// most 15 bytes).
pub fn threads_named(pid: u32, name: &str) -> Vec<i32> {
    let comm = &name[..name.len().min(15)];
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .map(|dir| {
            dir.flatten()
                .filter(|t| {
                    std::fs::read_to_string(t.path().join("comm"))
                        .is_ok_and(|c| c.trim_end() == comm)
                })
                .filter_map(|t| t.file_name().to_str()?.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// Stops the threads of `pid` with these names; panics when one is not
/// there. `Err` when this machine does not let a parent trace its child
/// (a container whose seccomp profile or a Yama `ptrace_scope` of 2 or 3
/// forbids it): the caller then says so and tests what it can without.
pub fn freeze(pid: u32, names: &[&str]) -> Result<Frozen, String> {
    let mut frozen = Frozen { tids: Vec::new() };
    for name in names {
        let tids = threads_named(pid, name);
        assert!(!tids.is_empty(), "no thread {name:?} in process {pid}");
        for tid in tids {
            let tid = Pid::from_raw(tid);
            match ptrace::seize(tid, ptrace::Options::empty()) {
                Ok(()) => {}
                Err(e @ (nix::errno::Errno::EPERM | nix::errno::Errno::EACCES)) => {
                    return Err(format!("PTRACE_SEIZE of thread {tid} refused: {e}"));
                }
                Err(e) => panic!("PTRACE_SEIZE of thread {tid}: {e}"),
            }
            frozen.tids.push(tid);
            ptrace::interrupt(tid).expect("PTRACE_INTERRUPT");
            // The stop is reported like a child's: wait for it.
            waitpid(tid, Some(WaitPidFlag::__WALL)).expect("the thread stops");
        }
    }
    Ok(frozen)
}

impl Drop for Frozen {
    fn drop(&mut self) {
        for tid in &self.tids {
            let _ = ptrace::detach(*tid, None);
        }
    }
}
