//! Running the binary and the Python oracle in temporary directories.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Exit code and captured output of a command.
pub struct Out {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Out {
    /// Panics with the output unless the command exited 0.
    pub fn ok(self) -> Self {
        assert_eq!(
            self.code, 0,
            "command failed\nstdout:\n{}\nstderr:\n{}",
            self.stdout, self.stderr
        );
        self
    }
}

pub fn run(cmd: &mut Command) -> Out {
    let o = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    Out {
        code: o.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// Runs `ptpdata ARGS`.
pub fn ptpdata<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Out {
    run(Command::new(env!("CARGO_BIN_EXE_ptpdata")).args(args))
}

/// Runs `ptpdata ingest SRC --out OUT -q EXTRA…`.
pub fn ingest(src: &Path, out: &Path, extra: &[&str]) -> Out {
    let mut args: Vec<std::ffi::OsString> = vec![
        "ingest".into(),
        src.into(),
        "--out".into(),
        out.into(),
        "-q".into(),
    ];
    args.extend(extra.iter().map(|s| s.into()));
    ptpdata(&args)
}

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("cli/ has a parent")
        .to_path_buf()
}

/// A file of the shared real test data.
pub fn testdata(rel: &str) -> PathBuf {
    let p = repo().join("../shared/testdata").join(rel);
    assert!(
        p.exists(),
        "{} is missing: the shared test data must sit beside the checkout",
        p.display()
    );
    p
}

/// The project venv's Python (made by scripts/setup.sh; scripts/test.sh adds the test oracles).
pub fn python() -> PathBuf {
    let p = std::env::var_os("PTPDATA_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/python"));
    assert!(
        p.exists(),
        "{} not found: run scripts/test.sh, or scripts/setup.sh --dev first (it creates the test venv)",
        p.display()
    );
    p
}

/// Runs one of the oracle scripts in `tests/e2e/py/`.
pub fn py<S: AsRef<std::ffi::OsStr>>(script: &str, args: &[S]) -> Out {
    run(Command::new(python())
        .arg(repo().join("tests/e2e/py").join(script))
        .args(args))
}

/// Writes an h5py fixture (`good` or a bad-input variant, see make_robomimic.py).
pub fn fixture(dir: &Path, variant: &str) -> PathBuf {
    let p = dir.join(format!("{variant}.hdf5"));
    py("make_robomimic.py", &[p.as_os_str(), variant.as_ref()]).ok();
    p
}

/// Runs an oracle script that prints `OK …` when `store` is right, and returns what it printed.
pub fn oracle<S: AsRef<std::ffi::OsStr>>(script: &str, args: &[S], store: &Path) -> String {
    let o = py(script, args);
    assert!(
        o.code == 0 && o.stdout.starts_with("OK"),
        "{script} rejected {}:\n{}\n{}",
        store.display(),
        o.stdout,
        o.stderr
    );
    o.stdout
}

/// Checks a store against its source with the h5py + pyarrow oracle.
pub fn check_store(src: &Path, store: &Path, opts: &str) {
    oracle(
        "check_store.py",
        &[src.as_os_str(), store.as_os_str(), opts.as_ref()],
        store,
    );
}

/// Parses `manifest.json` of a store.
pub fn manifest(store: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(store.join("manifest.json")).expect("manifest exists"))
        .expect("manifest parses")
}

/// Entries of `dir` whose names contain `.tmp-` (left-over temporary stores).
pub fn temp_leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.contains(".tmp-"))
                .collect()
        })
        .unwrap_or_default()
}

/// A fresh temporary directory.
pub fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

/// `ptpdata demo --no-train` into `dir/demo`: a generated robomimic file of `episodes` demos (two
/// 84x84 cameras and low-dim observations); returns its path.
pub fn demo_hdf5(dir: &Path, episodes: usize) -> PathBuf {
    let demo = dir.join("demo");
    ptpdata(&[
        "demo".as_ref(),
        "--out".as_ref(),
        demo.as_os_str(),
        "--episodes".as_ref(),
        episodes.to_string().as_ref(),
        "--json".as_ref(),
        "--no-train".as_ref(),
    ])
    .ok();
    demo.join("demo.hdf5")
}
