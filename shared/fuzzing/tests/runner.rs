//! The runner itself: a panicking case and a hanging case are caught,
//! counted and saved, and the campaign goes on past them.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use lodestar_fuzzing::{run_target, InputKind, Options, Rejected, SeedFile, Target};

/// A parser with two planted bugs: it panics on an input starting with `P`
/// and loops forever on one starting with `H`.
struct Planted;

impl Target for Planted {
    fn name(&self) -> &'static str {
        "planted"
    }
    fn prepare(&self, _seeds: &Path, _scratch: &Path) -> Result<Vec<SeedFile>, String> {
        Ok(vec![SeedFile {
            name: "input.txt".into(),
            bytes: b"ok 1\n".to_vec(),
            kind: InputKind::Text,
        }])
    }
    fn on_disk(&self) -> bool {
        false
    }
    fn fix_up(&self, _file: &SeedFile, bytes: &mut Vec<u8>, rng: &mut rand::rngs::StdRng) {
        use rand::Rng;
        // Plant a few of each bug among the cases.
        match rng.random_range(0..100) {
            0 => bytes.insert(0, b'P'),
            1 if rng.random_bool(0.5) => bytes.insert(0, b'H'),
            _ => {}
        }
    }
    fn run(&self, _scratch: &Path, file: &SeedFile, bytes: &[u8]) -> Result<(), Rejected> {
        match bytes.first() {
            Some(b'P') => panic!("planted panic"),
            Some(b'H') => loop {
                std::thread::park();
            },
            Some(b'o') => Ok(()),
            _ => Err(Rejected {
                kind: "not ok".into(),
                message: format!("{}: does not start with ok", file.name),
            }),
        }
    }
}

#[test]
fn panics_and_hangs_are_caught_counted_and_saved() {
    let out = std::env::temp_dir().join(format!("lodestar-fuzz-runner-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let options = Options {
        cases: 600,
        seed: 5,
        // Long enough that a loaded machine does not turn a slow case into a hang.
        timeout: Duration::from_millis(1500),
        seeds: out.clone(),
        out: out.clone(),
        max_hangs: 100,
    };
    let report = run_target(Arc::new(Planted), &options, &|_, _| {}).unwrap();
    assert_eq!(
        report.cases, 600,
        "every case ran, past the panics and hangs"
    );
    assert!(report.panics >= 2, "{report:?}");
    assert!(report.hangs >= 1, "{report:?}");
    assert_eq!(
        report.valid + report.errors + report.panics + report.hangs,
        600
    );
    assert!(report.valid > 0 && report.errors > 0, "{report:?}");
    assert_eq!(report.unnamed_errors, 0);
    let panic = report
        .failures
        .iter()
        .find(|f| f.message.contains("planted panic"))
        .expect("the panic's message is kept");
    assert!(
        panic.message.contains("runner.rs"),
        "with its location: {}",
        panic.message
    );
    let saved = std::fs::read(&panic.saved).expect("the crashing input is saved");
    assert_eq!(saved.first(), Some(&b'P'));
    let hung_inputs: Vec<Vec<u8>> = report
        .failures
        .iter()
        .filter(|f| f.message.contains("no answer"))
        .map(|f| std::fs::read(&f.saved).expect("the hanging input is saved"))
        .collect();
    assert!(
        hung_inputs.iter().any(|b| b.first() == Some(&b'H')),
        "the planted hang is among the hangs: {report:?}"
    );
    let _ = std::fs::remove_dir_all(&out);
}
