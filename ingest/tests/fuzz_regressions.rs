//! Replays every committed fuzz input — the seeds (`fuzz/seeds/TARGET/`) and the minimised inputs
//! that once crashed a target (`fuzz/regressions/TARGET/`) — through the same entry points the
//! cargo-fuzz targets call, on stable. Each must return (an error is fine); a panic fails here.

use std::path::Path;

use ptpdata_ingest::fuzz_entry::TARGETS;

fn replay(kind: &str) -> usize {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz")
        .join(kind);
    let mut n = 0;
    for (name, entry) in TARGETS {
        let Ok(rd) = std::fs::read_dir(root.join(name)) else {
            continue;
        };
        let mut files: Vec<_> = rd.flatten().map(|e| e.path()).collect();
        files.sort();
        for f in files {
            let data = std::fs::read(&f).unwrap();
            let r = std::panic::catch_unwind(|| entry(&data));
            assert!(r.is_ok(), "{name}: {} panics", f.display());
            n += 1;
        }
    }
    n
}

#[test]
fn seeds_run_through_every_target() {
    let n = replay("seeds");
    assert!(n >= TARGETS.len(), "only {n} seed inputs found");
    for (name, _) in TARGETS {
        let d = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fuzz/seeds")
            .join(name);
        assert!(d.is_dir(), "no seeds for {name}");
    }
}

#[test]
fn minimised_crashers_stay_fixed() {
    replay("regressions");
}
