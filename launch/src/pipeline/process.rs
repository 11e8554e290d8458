//! One stage process: started pinned to the run's cores with its output in
//! `DIR/logs/`, watched for its exit, signalled. The [`Supervisor`] decides
//! when to start and stop them.
//!
//! [`Supervisor`]: super::supervisor::Supervisor

use std::fs::File;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

use anyhow::{Context, Result};

/// One running stage process.
pub struct StageProcess {
    /// Instance number.
    pub instance: u32,
    /// The binary it runs.
    pub binary: PathBuf,
    /// The OS process.
    pub child: Child,
    /// Its log file.
    pub log: PathBuf,
}

impl StageProcess {
    /// The exit status, if it has exited.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Sends `signal` to it.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on a pid we own; at worst it fails with ESRCH.
        unsafe { libc::kill(self.child.id() as i32, signal) };
    }

    /// Moves the nice value of every thread of it by `delta`, within
    /// -20..=19. Nice is per thread on Linux and some threads set their own
    /// (the Foxglove bridge's +10, the replay's prefetch thread's +10), so a
    /// promoted spare takes off the [`SPARE_NICE`] it was started with
    /// rather than going to 0. Lowering it needs CAP_SYS_NICE or a high
    /// enough RLIMIT_NICE.
    pub fn renice_by(&self, delta: i32) -> Result<()> {
        let pid = self.child.id();
        let tasks = format!("/proc/{pid}/task");
        let entries = std::fs::read_dir(&tasks).with_context(|| format!("cannot list {tasks}"))?;
        for entry in entries.flatten() {
            let Ok(tid) = entry.file_name().to_string_lossy().parse::<libc::id_t>() else {
                continue;
            };
            // SAFETY: getpriority(2) and setpriority(2) on a thread of our
            // child; errno is this thread's. At worst they fail.
            let (now, set) = unsafe {
                *libc::__errno_location() = 0;
                let now = libc::getpriority(libc::PRIO_PROCESS, tid);
                if now == -1 && *libc::__errno_location() != 0 {
                    continue; // the thread has ended since the listing
                }
                let set = libc::setpriority(libc::PRIO_PROCESS, tid, (now + delta).clamp(-20, 19));
                (now, set)
            };
            if set != 0 {
                anyhow::bail!(
                    "cannot move nice {now} by {delta} on thread {tid} of pid {pid}: {}",
                    std::io::Error::last_os_error()
                );
            }
        }
        Ok(())
    }

    /// The last lines of its log, for error messages.
    pub fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(8)..].join("\n")
    }
}

/// How a process ended, in words.
pub fn describe(status: &ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// The binary of process `stage` shipped beside the `lodestar` executable:
/// `lodestar-STAGE`.
pub fn default_binary(stage: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the lodestar executable")?;
    let dir = exe
        .parent()
        .context("the lodestar executable has no folder")?;
    let path = dir.join(format!("lodestar-{stage}"));
    anyhow::ensure!(
        path.exists(),
        "stage binary {} is missing (build the workspace: cargo build --release)",
        path.display()
    );
    Ok(path)
}

/// How a process is started: serving at once or in standby, and at what
/// nice value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// Serves at once (instance 0 of each stage).
    Active,
    /// Attaches and waits for a hand-over (a swap's or restart's successor).
    Standby,
    /// A warm spare: standby at nice +[`SPARE_NICE`], so that loading it
    /// yields the CPUs to the stages in flight; promoted, it is reniced by
    /// -[`SPARE_NICE`] ([`StageProcess::renice_by`]).
    Spare,
}

/// How much nicer than the launcher a spare loads and waits.
pub const SPARE_NICE: i32 = 10;

/// Starts `binary` as instance `instance` of `stage`, pinned to `cores`, its
/// output going to `DIR/logs/STAGE-INSTANCE.log`.
pub fn spawn(
    stage: &str,
    instance: u32,
    binary: &Path,
    config: &Path,
    out: &Path,
    cores: &[usize],
    start: Start,
) -> Result<StageProcess> {
    let standby = start != Start::Active;
    let nice = if start == Start::Spare { SPARE_NICE } else { 0 };
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let log = logs.join(format!("{stage}-{instance}.log"));
    let file = File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
    let mut cmd = Command::new(binary);
    cmd.arg("--config")
        .arg(config)
        .arg("--instance")
        .arg(instance.to_string())
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    if standby {
        cmd.arg("--standby");
    }
    let cores = cores.to_vec();
    // SAFETY: between fork and exec only async-signal-safe calls: prctl,
    // sigset and pthread_sigmask, getpriority and setpriority, CPU_SET and
    // sched_setaffinity on the child itself.
    unsafe {
        cmd.pre_exec(move || {
            // A stage does not outlive its launcher.
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            // The launcher blocks SIGCHLD (it reads it from a signalfd): not the stage.
            let mut unblock: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut unblock);
            libc::sigaddset(&mut unblock, libc::SIGCHLD);
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &unblock, std::ptr::null_mut());
            if nice != 0 {
                // Nicer than the launcher by `nice`, which promotion takes back.
                let now = libc::getpriority(libc::PRIO_PROCESS, 0);
                libc::setpriority(libc::PRIO_PROCESS, 0, (now + nice).min(19));
            }
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &c in &cores {
                libc::CPU_SET(c, &mut set);
            }
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot start {} for stage {stage}", binary.display()))?;
    Ok(StageProcess {
        instance,
        binary: binary.to_path_buf(),
        child,
        log,
    })
}

/// The CPUs this process may run on.
pub fn available_cores() -> Vec<usize> {
    // SAFETY: sched_getaffinity writes into the set we pass.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}
