//! The runner: cases from the mutator, each run on a worker thread under
//! `catch_unwind` and a watchdog, counted by outcome.
//!
//! A worker owns a scratch folder holding a copy of the target's seed
//! files; a case overwrites one of them, runs the target, and puts the seed
//! back. The runner waits for each case at most the timeout: a case that
//! does not answer in time is a hang, its input is saved, and the stuck
//! worker is abandoned for a fresh one with its own scratch folder. A panic
//! is caught on the worker, its message and location recorded, its input
//! saved, and the campaign goes on.

use std::any::Any;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Once};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::mutate::{InputKind, Mutator};

/// One input file of a target, as its seed holds it.
#[derive(Clone, Debug)]
pub struct SeedFile {
    /// Path relative to the worker's scratch folder (also the name errors are checked for).
    pub name: String,
    /// The seed's bytes.
    pub bytes: Vec<u8>,
    /// Which edits apply.
    pub kind: InputKind,
}

/// Why a target refused an input: a short kind (counted) and the full message.
#[derive(Clone, Debug)]
pub struct Rejected {
    /// The kind of error, for the table (a variant name or the message's shape).
    pub kind: String,
    /// The error as a user sees it.
    pub message: String,
}

/// A parser (and what its consumer does next) under test.
pub trait Target: Send + Sync {
    /// Name on the command line and in the report.
    fn name(&self) -> &'static str;
    /// Copies what the target reads from the seed folder `seeds` into the
    /// empty `scratch` folder; returns the files to mutate.
    fn prepare(&self, seeds: &Path, scratch: &Path) -> Result<Vec<SeedFile>, String>;
    /// Whether the runner writes each case to its file before [`Target::run`]
    /// (false for inputs that are not files, such as messages).
    fn on_disk(&self) -> bool {
        true
    }
    /// Adjusts a mutated input before it is run (a map file's checksum
    /// recomputed, say, so that the edits reach the checks behind it).
    fn fix_up(&self, _file: &SeedFile, _bytes: &mut Vec<u8>, _rng: &mut StdRng) {}
    /// Runs the parser on the case (`bytes` is what `file` now holds) and
    /// whatever the consumer does with a valid result. A broken invariant of
    /// a valid result (a NaN state from a validated message, say) is a panic.
    fn run(&self, scratch: &Path, file: &SeedFile, bytes: &[u8]) -> Result<(), Rejected>;
    /// Whether an error names the file or field it is about.
    fn names_its_input(&self, scratch: &Path, file: &SeedFile, message: &str) -> bool {
        let base = Path::new(&file.name)
            .file_name()
            .map_or(file.name.clone(), |n| n.to_string_lossy().into_owned());
        message.contains(&base) || message.contains(&scratch.display().to_string())
    }
}

/// How to run a campaign.
#[derive(Clone, Debug)]
pub struct Options {
    /// Cases per target.
    pub cases: u64,
    /// Seed of the campaign (each target's generator is derived from it and the target's name).
    pub seed: u64,
    /// Longest a case may take before it is a hang.
    pub timeout: Duration,
    /// Folder of the seed files (`tests/data/fuzz-seeds`).
    pub seeds: PathBuf,
    /// Where crashing and hanging inputs are saved (`crashes/`, `hangs/`).
    pub out: PathBuf,
    /// A target stops after this many hangs (each leaves a thread behind).
    pub max_hangs: u64,
}

/// A saved failing input.
#[derive(Clone, Debug, Serialize)]
pub struct Failure {
    /// Case number within the target.
    pub case: u64,
    /// The file that was mutated.
    pub file: String,
    /// The panic message and location, or the hang's timeout.
    pub message: String,
    /// Where the input was saved.
    pub saved: String,
}

/// One target's counts.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TargetReport {
    /// Target name.
    pub target: String,
    /// Cases run.
    pub cases: u64,
    /// Inputs accepted (a valid result).
    pub valid: u64,
    /// Inputs refused with an error.
    pub errors: u64,
    /// Errors that name neither the file nor the field.
    pub unnamed_errors: u64,
    /// Panics (including broken invariants of valid results).
    pub panics: u64,
    /// Cases that did not finish within the timeout.
    pub hangs: u64,
    /// Errors by kind.
    pub errors_by_kind: BTreeMap<String, u64>,
    /// A few unnamed error messages.
    pub unnamed_examples: Vec<String>,
    /// The panics and hangs, with their saved inputs.
    pub failures: Vec<Failure>,
    /// Slowest case, ms.
    pub slowest_case_ms: f64,
    /// Wall time of the target, s.
    pub seconds: f64,
}

/// The whole campaign's counts.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    /// Campaign seed.
    pub seed: u64,
    /// Cases per target asked for.
    pub cases_per_target: u64,
    /// Cases run over all targets.
    pub cases: u64,
    /// Panics over all targets.
    pub panics: u64,
    /// Hangs over all targets.
    pub hangs: u64,
    /// Unnamed errors over all targets.
    pub unnamed_errors: u64,
    /// Per target.
    pub targets: Vec<TargetReport>,
}

/// Most kinds kept per target; rarer ones are counted as `other`.
const MAX_KINDS: usize = 48;
/// Unnamed error messages kept per target.
const MAX_EXAMPLES: usize = 5;

thread_local! {
    /// The last panic on this thread: message and location.
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Installs (once) a panic hook that keeps fuzz workers' panics quiet and
/// records them; other threads' panics go to the previous hook.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let worker = std::thread::current()
                .name()
                .is_some_and(|n| n.starts_with("fuzz-"));
            if worker {
                let location = info
                    .location()
                    .map_or(String::new(), |l| format!(" at {}:{}", l.file(), l.line()));
                let text = payload_text(info.payload());
                LAST_PANIC.with(|p| *p.borrow_mut() = Some(format!("{text}{location}")));
            } else {
                previous(info);
            }
        }));
    });
}

fn payload_text(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic with a non-text payload".into()
    }
}

/// A case sent to a worker: which seed file and the bytes to put there.
struct Job {
    file: usize,
    bytes: Vec<u8>,
}

/// What a worker answers.
enum Answer {
    Done(Result<(), Rejected>),
    Panicked(String),
}

/// A worker thread and its channels.
struct Worker {
    jobs: mpsc::Sender<Job>,
    answers: mpsc::Receiver<Answer>,
    scratch: PathBuf,
}

impl Worker {
    fn start(target: Arc<dyn Target>, options: &Options, number: u64) -> Result<Self, String> {
        let scratch = scratch_root().join(format!(
            "lodestar-fuzz-{}-{}-{number}",
            std::process::id(),
            target.name()
        ));
        let _ = std::fs::remove_dir_all(&scratch);
        std::fs::create_dir_all(&scratch)
            .map_err(|e| format!("scratch folder {}: {e}", scratch.display()))?;
        let files = target.prepare(&options.seeds, &scratch)?;
        let (jobs, job_rx) = mpsc::channel::<Job>();
        let (answer_tx, answers) = mpsc::channel();
        let dir = scratch.clone();
        std::thread::Builder::new()
            .name(format!("fuzz-{}-{number}", target.name()))
            .spawn(move || {
                for job in job_rx {
                    let file = &files[job.file];
                    let path = dir.join(&file.name);
                    let answer = match catch_unwind(AssertUnwindSafe(|| {
                        if target.on_disk() {
                            std::fs::write(&path, &job.bytes).map_err(|e| Rejected {
                                kind: "scratch write".into(),
                                message: format!("cannot write {}: {e}", path.display()),
                            })?;
                        }
                        target.run(&dir, file, &job.bytes)
                    })) {
                        Ok(result) => Answer::Done(result),
                        Err(payload) => Answer::Panicked(
                            LAST_PANIC
                                .with(|p| p.borrow_mut().take())
                                .unwrap_or_else(|| payload_text(payload.as_ref())),
                        ),
                    };
                    if target.on_disk() {
                        // Put the seed back for the next case (the target may have
                        // written beside it, e.g. GDAL's .aux.xml; those are harmless).
                        let _ = std::fs::write(&path, &file.bytes);
                    }
                    if answer_tx.send(answer).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| format!("cannot start a fuzz worker: {e}"))?;
        Ok(Self {
            jobs,
            answers,
            scratch,
        })
    }
}

/// Where the workers' scratch folders go: `/dev/shm` when there is one
/// (a case writes and restores a file: memory, not a disk, takes that), else
/// the temporary folder.
fn scratch_root() -> PathBuf {
    let shm = Path::new("/dev/shm");
    if shm.is_dir() {
        shm.into()
    } else {
        std::env::temp_dir()
    }
}

/// FNV-1a of a name: each target's generator differs for one campaign seed.
fn name_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl Failure {
    /// The failure of `case`, its input saved in `dir` beside a text file
    /// saying what it did (`saved` says where, or why it could not be).
    fn saved(
        dir: &Path,
        target: &str,
        case: u64,
        file: &SeedFile,
        bytes: &[u8],
        message: String,
    ) -> Self {
        let base = file.name.replace(['/', '\\'], "_");
        let path = dir.join(format!("{target}-case{case}-{base}"));
        let written = std::fs::create_dir_all(dir)
            .and_then(|_| std::fs::write(&path, bytes))
            .and_then(|_| {
                std::fs::write(
                    // Beside it, not over it (the input may itself end in .txt).
                    PathBuf::from(format!("{}.what.txt", path.display())),
                    format!(
                        "target {target}, case {case}, file {}\n{message}\n",
                        file.name
                    ),
                )
            });
        let saved = match written {
            Ok(()) => path.display().to_string(),
            Err(e) => format!("not saved ({}: {e})", path.display()),
        };
        Self {
            case,
            file: file.name.clone(),
            message,
            saved,
        }
    }
}

/// The error's shape as a kind: its last line (a parser's message after
/// its snippet), digits and quoted text blanked.
pub fn kind_of_message(message: &str) -> String {
    let line = message
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("")
        .trim();
    let mut out = String::new();
    let mut quote: Option<char> = None;
    for c in line.chars() {
        match quote {
            Some(q) if c == q => {
                quote = None;
                out.push('…');
                out.push(c);
            }
            Some(_) => {}
            None if c == '\'' || c == '`' || c == '"' => {
                quote = Some(c);
                out.push(c);
            }
            None if c.is_ascii_digit() => {
                if !out.ends_with('#') {
                    out.push('#');
                }
            }
            None => out.push(c),
        }
        if out.chars().count() >= 60 {
            break;
        }
    }
    out
}

/// The variant name at the start of a `Debug` rendering (`Truncated { .. }` gives `Truncated`).
pub fn kind_of_debug(debug: &str) -> String {
    debug
        .chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

/// Runs `options.cases` cases of `target`; `progress(done)` every thousand.
pub fn run_target(
    target: Arc<dyn Target>,
    options: &Options,
    progress: &dyn Fn(&str, u64),
) -> Result<TargetReport, String> {
    install_panic_hook();
    let name = target.name();
    let started = Instant::now();
    let mut workers = 0u64;
    let mut worker = Worker::start(target.clone(), options, workers)?;
    // The seeds as the first worker prepared them (every worker prepares the same).
    let files = target.prepare(&options.seeds, &worker.scratch)?;
    if files.is_empty() {
        return Err(format!(
            "target {name}: no seed files in {}",
            options.seeds.display()
        ));
    }
    let mut mutator = Mutator::new(StdRng::seed_from_u64(options.seed ^ name_hash(name)));
    let mut report = TargetReport {
        target: name.into(),
        ..Default::default()
    };
    for case in 0..options.cases {
        let index = mutator.rng().random_range(0..files.len());
        let file = &files[index];
        let others: Vec<&[u8]> = files
            .iter()
            .filter(|f| f.kind == file.kind)
            .map(|f| f.bytes.as_slice())
            .collect();
        let mut bytes = mutator.mutate(&file.bytes, &others, file.kind);
        target.fix_up(file, &mut bytes, mutator.rng());
        let t0 = Instant::now();
        worker
            .jobs
            .send(Job {
                file: index,
                bytes: bytes.clone(),
            })
            .map_err(|_| format!("target {name}: the worker stopped"))?;
        report.cases += 1;
        match worker.answers.recv_timeout(options.timeout) {
            Ok(Answer::Done(Ok(()))) => report.valid += 1,
            Ok(Answer::Done(Err(rejected))) => {
                report.errors += 1;
                let kinds = report.errors_by_kind.len();
                let key = if kinds < MAX_KINDS || report.errors_by_kind.contains_key(&rejected.kind)
                {
                    rejected.kind
                } else {
                    "other".into()
                };
                *report.errors_by_kind.entry(key).or_default() += 1;
                if !target.names_its_input(&worker.scratch, file, &rejected.message) {
                    report.unnamed_errors += 1;
                    if report.unnamed_examples.len() < MAX_EXAMPLES {
                        report
                            .unnamed_examples
                            .push(format!("{}: {}", file.name, rejected.message));
                    }
                }
            }
            Ok(Answer::Panicked(message)) => {
                report.panics += 1;
                let dir = options.out.join("crashes");
                report
                    .failures
                    .push(Failure::saved(&dir, name, case, file, &bytes, message));
            }
            Err(mpsc::RecvTimeoutError::Timeout) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                report.hangs += 1;
                let message = format!("no answer within {} ms", options.timeout.as_millis());
                let dir = options.out.join("hangs");
                report
                    .failures
                    .push(Failure::saved(&dir, name, case, file, &bytes, message));
                if report.hangs >= options.max_hangs {
                    break;
                }
                // The stuck worker keeps its thread and scratch folder; a fresh one goes on.
                workers += 1;
                worker = Worker::start(target.clone(), options, workers)?;
            }
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        report.slowest_case_ms = report.slowest_case_ms.max(ms);
        if (case + 1) % 1000 == 0 {
            progress(name, case + 1);
        }
    }
    drop(worker.jobs);
    let _ = worker.answers.recv_timeout(options.timeout);
    let _ = std::fs::remove_dir_all(&worker.scratch);
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Runs every target in turn and sums the counts.
pub fn run_all(
    targets: &[Arc<dyn Target>],
    options: &Options,
    progress: &dyn Fn(&str, u64),
) -> Result<Report, String> {
    let mut report = Report {
        seed: options.seed,
        cases_per_target: options.cases,
        ..Default::default()
    };
    for target in targets {
        let t = run_target(target.clone(), options, progress)?;
        report.cases += t.cases;
        report.panics += t.panics;
        report.hangs += t.hangs;
        report.unnamed_errors += t.unnamed_errors;
        report.targets.push(t);
    }
    Ok(report)
}

impl Report {
    /// The table `lodestar fuzz` prints.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<12} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6} {:>9} {:>8}\n",
            "target", "cases", "valid", "errors", "unnamed", "panics", "hangs", "slow_ms", "secs"
        );
        for t in &self.targets {
            out += &format!(
                "{:<12} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6} {:>9.1} {:>8.1}\n",
                t.target,
                t.cases,
                t.valid,
                t.errors,
                t.unnamed_errors,
                t.panics,
                t.hangs,
                t.slowest_case_ms,
                t.seconds
            );
        }
        out += &format!(
            "{:<12} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6}\n",
            "total",
            self.cases,
            self.targets.iter().map(|t| t.valid).sum::<u64>(),
            self.targets.iter().map(|t| t.errors).sum::<u64>(),
            self.unnamed_errors,
            self.panics,
            self.hangs
        );
        for t in &self.targets {
            for f in &t.failures {
                out += &format!(
                    "{} case {} ({}): {} -> {}\n",
                    t.target, f.case, f.file, f.message, f.saved
                );
            }
            for e in &t.unnamed_examples {
                out += &format!("{} unnamed error: {e}\n", t.target);
            }
        }
        out
    }
}
