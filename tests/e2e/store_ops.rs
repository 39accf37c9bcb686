//! Store life cycle through the CLI: refuse / overwrite / append, validate on damage, info,
//! stats, and recovery from a killed writer.

use crate::util::*;

#[test]
fn existing_store_is_refused_then_overwritten() {
    let d = tmp();
    let store = d.path().join("s");
    let lift = testdata("robosuite/lift-1.4.1.hdf5");
    let stack = testdata("robosuite/stack-1.0.1.hdf5");
    ingest(&lift, &store, &[]).ok();
    let before = manifest(&store);
    let o = ingest(&stack, &store, &[]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("already exists") && o.stderr.contains("--overwrite"),
        "{}",
        o.stderr
    );
    assert_eq!(
        manifest(&store),
        before,
        "a refused ingest must not touch the store"
    );
    ingest(&stack, &store, &["--overwrite"]).ok();
    let after = manifest(&store);
    assert_eq!(after["num_episodes"], 1);
    assert!(after["sources"][0]["path"]
        .as_str()
        .unwrap()
        .ends_with("stack-1.0.1.hdf5"));
    check_store(&stack, &store, "{}");
    assert!(temp_leftovers(d.path()).is_empty());
}

#[test]
fn append_adds_episodes_as_a_new_version() {
    let d = tmp();
    let store = d.path().join("s");
    let lift = testdata("robosuite/lift-1.4.1.hdf5");
    ingest(&lift, &store, &[]).ok();
    let v1 = manifest(&store);
    let s1: serde_json::Value =
        serde_json::from_slice(&std::fs::read(store.join("stats.json")).unwrap()).unwrap();
    ingest(&lift, &store, &["--append"]).ok();
    let v2 = manifest(&store);
    assert_eq!(v2["version"], 2);
    assert_eq!(v2["num_episodes"], 6);
    assert_eq!(v2["num_frames"], 2 * v1["num_frames"].as_u64().unwrap());
    assert_ne!(v2["content_hash"], v1["content_hash"]);
    assert_eq!(v2["sources"].as_array().unwrap().len(), 2);
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let s2: serde_json::Value =
        serde_json::from_slice(&std::fs::read(store.join("stats.json")).unwrap()).unwrap();
    let a1 = &s1["features"]["actions"];
    let a2 = &s2["features"]["actions"];
    assert_eq!(a2["count"], 2 * a1["count"].as_u64().unwrap());
    for k in ["min", "max", "q01", "q50", "q99"] {
        assert_eq!(a1[k], a2[k], "{k}: the same data twice has the same {k}");
    }
    for (x, y) in a1["mean"]
        .as_array()
        .unwrap()
        .iter()
        .zip(a2["mean"].as_array().unwrap())
    {
        assert!((x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-12);
    }
    for (x, y) in a1["std"]
        .as_array()
        .unwrap()
        .iter()
        .zip(a2["std"].as_array().unwrap())
    {
        assert!((x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-9);
    }
    let info = ptpdata(&["info".as_ref(), store.as_os_str(), "--json".as_ref()]).ok();
    let j: serde_json::Value = serde_json::from_str(&info.stdout).unwrap();
    assert_eq!(j["episodes"], 6);
    // a store with other features refuses the append
    let stack = testdata("robosuite/stack-1.0.1.hdf5");
    let o = ingest(&stack, &store, &["--append"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("cannot append"), "{}", o.stderr);
    assert_eq!(manifest(&store), v2);
}

#[test]
fn validate_reports_damage_with_file_and_exit_1() {
    let d = tmp();
    let store = d.path().join("s");
    ingest(&testdata("robosuite/lift-1.4.1.hdf5"), &store, &[]).ok();
    let part = store.join("frames/part-00000.parquet");
    let mut bytes = std::fs::read(&part).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&part, &bytes).unwrap();
    let o = ptpdata(&["validate".as_ref(), store.as_os_str()]);
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(
        o.stderr.contains("frames/part-00000.parquet") && o.stderr.contains("blake3"),
        "{}",
        o.stderr
    );
    let j = ptpdata(&["validate".as_ref(), store.as_os_str(), "--json".as_ref()]);
    let r: serde_json::Value = serde_json::from_str(&j.stdout).unwrap();
    assert!(!r["problems"].as_array().unwrap().is_empty());
    std::fs::remove_file(store.join("stats.json")).unwrap();
    let o = ptpdata(&["validate".as_ref(), store.as_os_str()]);
    assert_eq!(o.code, 1);
    assert!(o.stderr.contains("stats.json"), "{}", o.stderr);
}

#[test]
fn uncommitted_or_missing_stores_are_not_stores() {
    let d = tmp();
    let half = d.path().join("half");
    std::fs::create_dir_all(half.join("frames")).unwrap();
    std::fs::write(half.join("episodes.parquet"), b"partial").unwrap();
    for cmd in ["info", "validate", "stats"] {
        let o = ptpdata(&[cmd.as_ref(), half.as_os_str()]);
        assert_eq!(o.code, 2, "{cmd}");
        assert!(o.stderr.contains("no manifest.json"), "{cmd}: {}", o.stderr);
    }
    // a non-empty directory that is not a store is never replaced
    let o = ingest(
        &testdata("robosuite/stack-1.0.1.hdf5"),
        &half,
        &["--overwrite"],
    );
    assert_eq!(o.code, 2);
    assert!(half.join("episodes.parquet").exists());
}

#[test]
fn stale_temporary_directory_of_a_killed_writer_is_cleaned() {
    let d = tmp();
    // pid 2^22+1 exceeds Linux's pid_max ceiling, so it is never alive.
    let stale = d.path().join(".s.tmp-4194305-1");
    std::fs::create_dir_all(stale.join("frames")).unwrap();
    let store = d.path().join("s");
    ingest(&testdata("robosuite/stack-1.0.1.hdf5"), &store, &[]).ok();
    assert!(!stale.exists());
    assert!(temp_leftovers(d.path()).is_empty());
}

#[test]
fn info_and_stats_human_and_json() {
    let d = tmp();
    let store = d.path().join("s");
    let src = fixture(d.path(), "good");
    ingest(&src, &store, &[]).ok();
    let o = ptpdata(&["info".as_ref(), store.as_os_str()]).ok();
    for needle in [
        "episodes     5",
        "obs.agentview_image",
        "image",
        "[32, 32, 3]",
        "train (4)",
        "robomimic",
    ] {
        assert!(o.stdout.contains(needle), "{needle:?} in\n{}", o.stdout);
    }
    let o = ptpdata(&["stats".as_ref(), store.as_os_str()]).ok();
    assert!(
        o.stdout.contains("per channel, scaled to [0, 1]") && o.stdout.contains("q50"),
        "{}",
        o.stdout
    );
    let o = ptpdata(&[
        "stats".as_ref(),
        store.as_os_str(),
        "--json".as_ref(),
        "--episodes".as_ref(),
        "--feature".as_ref(),
        "actions".as_ref(),
    ])
    .ok();
    let s: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(s["features"].as_object().unwrap().len(), 1);
    assert_eq!(s["episodes"].as_array().unwrap().len(), 5);
    let o = ptpdata(&[
        "stats".as_ref(),
        store.as_os_str(),
        "--feature".as_ref(),
        "nope".as_ref(),
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("actions"),
        "lists the features: {}",
        o.stderr
    );
}

#[test]
fn kill_9_mid_ingest_leaves_no_store_and_a_rerun_completes() {
    let d = tmp();
    let src = demo_hdf5(d.path(), 120);
    let store = d.path().join("s");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .args(["ingest", "-q", "--threads", "1", "--part-mib", "1", "--out"])
        .arg(&store)
        .arg(&src)
        .spawn()
        .unwrap();
    // Wait until the writer is demonstrably mid-way (its temporary store holds a frame part).
    let t0 = std::time::Instant::now();
    let mut killed_mid_write = false;
    while t0.elapsed() < std::time::Duration::from_secs(30) {
        let tmp_dirs = temp_leftovers(d.path());
        if let Some(t) = tmp_dirs.first() {
            if std::fs::read_dir(d.path().join(t).join("frames"))
                .map(|r| r.count() > 1)
                .unwrap_or(false)
            {
                child.kill().unwrap(); // SIGKILL
                killed_mid_write = true;
                break;
            }
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let _ = child.wait();
    if killed_mid_write {
        assert!(
            !store.exists(),
            "a killed ingest must not leave a visible store"
        );
        assert_eq!(
            temp_leftovers(d.path()).len(),
            1,
            "the killed writer's temporary directory is left"
        );
    }
    ingest(&src, &store, &[]).ok();
    assert!(
        temp_leftovers(d.path()).is_empty(),
        "the rerun removes the dead writer's temporary directory"
    );
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    assert_eq!(manifest(&store)["num_episodes"], 120);
    assert!(
        killed_mid_write,
        "the ingest finished before it could be killed; make the input larger"
    );
}

fn spawn_ingest(
    src: &std::path::Path,
    out: &std::path::Path,
    extra: &[&str],
) -> std::process::Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .arg("ingest")
        .arg(src)
        .arg("--out")
        .arg(out)
        .args(["-q", "--json", "--threads", "1"])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn concurrent_writers_of_one_store_lose_nothing() {
    let d = tmp();
    let src = demo_hdf5(d.path(), 40);
    let store = d.path().join("s");
    ingest(&src, &store, &["--name", "mine"]).ok();
    // four appends started together: all land, one version each, no episode lost
    let kids: Vec<_> = (0..4)
        .map(|_| spawn_ingest(&src, &store, &["--append"]))
        .collect();
    let mut versions = Vec::new();
    for k in kids {
        let o = k.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        versions.push(j["version"].as_u64().unwrap());
    }
    versions.sort();
    assert_eq!(versions, vec![2, 3, 4, 5]);
    let m = manifest(&store);
    assert_eq!(m["num_episodes"], 200);
    assert_eq!(m["version"], 5);
    assert_eq!(
        m["dataset_name"], "mine",
        "an append keeps the store's name"
    );
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();

    // two fresh ingests to one new path: one wins, the other says it exists
    let fresh = d.path().join("fresh");
    let kids: Vec<_> = (0..2).map(|_| spawn_ingest(&src, &fresh, &[])).collect();
    let outs: Vec<_> = kids
        .into_iter()
        .map(|k| k.wait_with_output().unwrap())
        .collect();
    let ok = outs.iter().filter(|o| o.status.success()).count();
    assert_eq!(ok, 1, "exactly one fresh ingest may win");
    let lost = outs.iter().find(|o| !o.status.success()).unwrap();
    assert_eq!(lost.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&lost.stderr).contains("already exists"),
        "{}",
        String::from_utf8_lossy(&lost.stderr)
    );
    assert_eq!(manifest(&fresh)["version"], 1);

    // a writer that cannot get the lock in time gives up with a clear message
    let lock = std::fs::File::create(d.path().join(".s.lock")).unwrap();
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor this test owns.
    assert_eq!(unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) }, 0);
    let before = manifest(&store);
    let o = ingest(&src, &store, &["--append", "--lock-wait", "0.3"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("being written by another process") && o.stderr.contains(".s.lock"),
        "{}",
        o.stderr
    );
    assert_eq!(manifest(&store), before);
    drop(lock);
    assert!(temp_leftovers(d.path()).is_empty());
}

#[test]
fn append_through_a_symlink_keeps_the_link() {
    let d = tmp();
    let lift = testdata("robosuite/lift-1.4.1.hdf5");
    let real = d.path().join("real");
    ingest(&lift, &real, &[]).ok();
    let link = d.path().join("link");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    ingest(&lift, &link, &["--append"]).ok();
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(manifest(&real)["version"], 2);
    assert_eq!(manifest(&link)["num_episodes"], 6);
}

/// Flips one bit in the middle of `p`.
fn flip(p: &std::path::Path) {
    let mut b = std::fs::read(p).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0x01;
    std::fs::write(p, b).unwrap();
}

#[test]
fn readers_refuse_corrupt_stores_instead_of_serving_them() {
    let d = tmp();
    let lift = testdata("robosuite/lift-1.4.1.hdf5");
    let store = d.path().join("s");
    ingest(&lift, &store, &[]).ok();
    let pristine = d.path().join("pristine");
    ingest(&lift, &pristine, &[]).ok();
    let reset = || {
        std::fs::remove_dir_all(&store).unwrap();
        ingest(&lift, &store, &[]).ok();
    };
    let s = store.as_os_str();
    // a bit flip in the frame part: sample and export fail, naming the file
    flip(&store.join("frames/part-00000.parquet"));
    // (a raw robosuite demo records only the simulator's `states`, which is observed only
    // when named)
    let o = ptpdata(&[
        "sample".as_ref(),
        s,
        "--obs".as_ref(),
        "states".as_ref(),
        "--show".as_ref(),
        "1".as_ref(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stdout);
    assert!(
        o.stderr.contains("frames/part-00000.parquet"),
        "{}",
        o.stderr
    );
    let out = d.path().join("x.hdf5");
    let o = ptpdata(&[
        "export".as_ref(),
        s,
        "--to".as_ref(),
        "robomimic".as_ref(),
        out.as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("frames/part-00000.parquet"),
        "{}",
        o.stderr
    );
    assert!(!out.exists());
    reset();
    // an edited stats.json is not printed
    let sp = store.join("stats.json");
    let t = std::fs::read_to_string(&sp)
        .unwrap()
        .replacen("\"count\": ", "\"count\": 1", 1);
    std::fs::write(&sp, t).unwrap();
    let o = ptpdata(&["stats".as_ref(), s]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("stats.json"), "{}", o.stderr);
    reset();
    // swapped rows in episodes.parquet (rewritten by pyarrow, a valid Parquet file)
    let o = py(
        "swap_episode_rows.py",
        &[store.join("episodes.parquet").as_os_str()],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let o = ptpdata(&[
        "export".as_ref(),
        s,
        "--to".as_ref(),
        "robomimic".as_ref(),
        out.as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("episodes.parquet"), "{}", o.stderr);
    assert!(!out.exists());
    let o = ptpdata(&["validate".as_ref(), s]);
    assert_eq!(o.code, 1, "{}", o.stderr);
    reset();
    // a corrupt manifest is a finding of validate (exit 1), an error for the others (exit 2)
    std::fs::write(store.join("manifest.json"), b"{\"format\": ").unwrap();
    let o = ptpdata(&["validate".as_ref(), s]);
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(o.stderr.contains("manifest.json"), "{}", o.stderr);
    let o = ptpdata(&["info".as_ref(), s]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("manifest.json"), "{}", o.stderr);
    // the untouched copy still reads
    ptpdata(&["validate".as_ref(), pristine.as_os_str()]).ok();
}
