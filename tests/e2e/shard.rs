//! Sharded ingest (`ingest --shard I/N`, `ptpdata commit`): the shards, run in any order, commit
//! to the store a single process writes (the same part files, byte for byte, checked by the
//! h5py + pyarrow oracle); partial sets, mixed plans and appends are refused by name; killed
//! shards and a killed commit lose nothing and a rerun finishes the work.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;

use crate::util::*;

fn shard(src: &Path, out: &Path, spec: &str, extra: &[&str]) -> Out {
    let mut a = vec!["--part-mib", "1", "--shard", spec, "--json"];
    a.extend_from_slice(extra);
    ingest(src, out, &a)
}

fn json(o: &Out) -> Value {
    serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", o.stdout))
}

/// The frame part and episode-table entries of a manifest (path, size, blake3).
fn data_files(store: &Path) -> Vec<Value> {
    let m = manifest(store);
    m["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["path"].as_str().unwrap() != "stats.json")
        .cloned()
        .collect()
}

fn stats(store: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(store.join("stats.json")).unwrap()).unwrap()
}

/// Every number of `a` within 1e-9 (relative) of `b`'s: the commit merges per-episode moments
/// in another order than a single process does.
pub(crate) fn close(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(y.abs()).max(1.0),
                "{at}: {x} vs {y}"
            );
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                close(p, q, &format!("{at}[{i}]"));
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(
                x.keys().collect::<Vec<_>>(),
                y.keys().collect::<Vec<_>>(),
                "{at}"
            );
            for (k, p) in x {
                close(p, &y[k], &format!("{at}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

fn plan_dir(out: &Path) -> PathBuf {
    let staging = PathBuf::from(format!("{}.shards", out.display()));
    let mut plans: Vec<PathBuf> = std::fs::read_dir(&staging)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert_eq!(plans.len(), 1, "{plans:?}");
    plans.remove(0)
}

#[test]
fn shards_in_any_order_commit_to_the_single_process_store() {
    let t = tmp();
    let src = demo_hdf5(t.path(), 12);
    let single = t.path().join("single");
    ingest(&src, &single, &["--part-mib", "1"]).ok();
    let out = t.path().join("sharded");

    let s2 = json(&shard(&src, &out, "2/3", &[]).ok());
    assert_eq!(s2["outcome"], "written");
    assert_eq!(s2["missing_shards"], serde_json::json!([0, 1]));
    assert!(!out.exists(), "nothing is visible before every shard is in");
    shard(&src, &out, "0/3", &[]).ok();

    // a partial set: status and commit name the missing shard; nothing is committed
    let st = ptpdata(&["commit".as_ref(), out.as_os_str(), "--status".as_ref()]);
    assert_eq!(st.code, 1, "{}", st.stderr);
    assert!(
        st.stderr.contains("2 of 3 shards staged; missing 1"),
        "{}",
        st.stderr
    );
    let c = ptpdata(&["commit".as_ref(), out.as_os_str()]);
    assert_ne!(c.code, 0);
    assert!(c.stderr.contains("missing shard(s) 1"), "{}", c.stderr);
    assert!(!out.exists());

    // the last shard commits
    let s1 = json(&shard(&src, &out, "1/3", &[]).ok());
    assert_eq!(s1["committed"], true, "{s1}");
    assert_eq!(
        s1["episodes_written"].as_u64().unwrap()
            + s2["episodes_written"].as_u64().unwrap()
            + json(&shard(&src, &out, "0/3", &[]).ok())["episodes_written"]
                .as_u64()
                .unwrap(),
        8,
        "the rerun of shard 0 writes nothing; shards 1 and 2 wrote 8 of the 12 episodes"
    );

    // the single-process store, file for file; statistics equal to rounding
    assert_eq!(data_files(&out), data_files(&single));
    assert_eq!(
        manifest(&out)["content_hash"],
        manifest(&single)["content_hash"]
    );
    close(&stats(&out), &stats(&single), "stats");
    ptpdata(&["validate".as_ref(), out.as_os_str()]).ok();
    check_store(&src, &out, "{}");

    // reruns after the commit change nothing
    let before = std::fs::read(out.join("manifest.json")).unwrap();
    let again = json(&shard(&src, &out, "1/3", &[]).ok());
    assert_eq!(again["outcome"], "already committed");
    let c = json(&ptpdata(&["commit".as_ref(), out.as_os_str(), "--json".as_ref()]).ok());
    assert_eq!(c["committed_now"], false);
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), before);
    let plan = plan_dir(&out);
    assert!(plan.join("COMMITTED").is_file());
    assert!(
        std::fs::read_dir(&plan)
            .unwrap()
            .flatten()
            .all(|e| !e.file_name().to_string_lossy().contains("shard-")),
        "the shard directories are removed once committed"
    );
}

#[test]
fn mixed_plans_bad_specs_and_appends_are_refused() {
    let t = tmp();
    let src = demo_hdf5(t.path(), 6);
    let out = t.path().join("s");
    shard(&src, &out, "0/2", &[]).ok();
    shard(&src, &out, "0/3", &[]).ok();
    let c = ptpdata(&["commit".as_ref(), out.as_os_str()]);
    assert_ne!(c.code, 0);
    assert!(c.stderr.contains("2 different plans"), "{}", c.stderr);
    assert!(!out.exists());

    for (spec, why) in [
        ("3/3", "below the count"),
        ("1", "expected I/N"),
        ("a/2", "not a whole number"),
    ] {
        let o = shard(&src, &out, spec, &[]);
        assert_eq!(o.code, 2, "{spec}: {}", o.stderr);
        assert!(o.stderr.contains(why), "{spec}: {}", o.stderr);
    }
    let o = shard(&src, &out, "0/2", &["--append"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("cannot be used with"), "{}", o.stderr);

    // a damaged shard record is named, and nothing is committed
    let t2 = tmp();
    let out2 = t2.path().join("s");
    shard(&src, &out2, "0/2", &["--no-commit"]).ok();
    let rec = plan_dir(&out2).join("shard-00000-of-00002/shard.json");
    std::fs::write(&rec, b"{\"format\": 1").unwrap();
    // shard 1 stages, then cannot read the set: an error naming the damaged record
    let o = shard(&src, &out2, "1/2", &[]);
    assert_ne!(o.code, 0);
    assert!(
        o.stderr.contains("shard-00000-of-00002/shard.json"),
        "{}",
        o.stderr
    );
    let c = ptpdata(&["commit".as_ref(), out2.as_os_str()]);
    assert_ne!(c.code, 0);
    assert!(
        c.stderr.contains("shard-00000-of-00002/shard.json")
            && c.stderr.contains("not a shard record"),
        "{}",
        c.stderr
    );
    assert!(!out2.exists());

    // a store that already exists and was not made by these shards
    let other = t.path().join("other");
    ingest(&src, &other, &[]).ok();
    let o = shard(&src, &other, "0/2", &[]);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("already exists"), "{}", o.stderr);
    let c = ptpdata(&["commit".as_ref(), other.as_os_str()]);
    assert_ne!(c.code, 0);
    assert!(c.stderr.contains("no shards are staged"), "{}", c.stderr);
}

#[test]
fn killed_shards_and_a_killed_commit_lose_nothing() {
    let t = tmp();
    let src = demo_hdf5(t.path(), 24);
    let single = t.path().join("single");
    ingest(&src, &single, &["--part-mib", "1"]).ok();
    let out = t.path().join("s");

    // kill -9 shard 1 at several points; whatever it left, the staging stays consistent
    for ms in [20u64, 80, 200] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ptpdata"))
            .args([
                "ingest".as_ref(),
                src.as_os_str(),
                "--out".as_ref(),
                out.as_os_str(),
            ])
            .args(["-q", "--part-mib", "1", "--shard", "1/2", "--no-commit"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(ms));
        let _ = child.kill();
        let _ = child.wait();
        assert!(!out.exists());
        let staging = PathBuf::from(format!("{}.shards", out.display()));
        if let Ok(rd) = std::fs::read_dir(&staging) {
            for plan in rd.flatten() {
                for d in std::fs::read_dir(plan.path()).unwrap().flatten() {
                    let n = d.file_name().to_string_lossy().into_owned();
                    assert!(
                        n.contains(".tmp-") || d.path().join("shard.json").is_file(),
                        "{n}: a shard directory without its record"
                    );
                }
            }
        }
    }
    shard(&src, &out, "1/2", &["--no-commit"]).ok();
    shard(&src, &out, "0/2", &["--no-commit"]).ok();
    let plan = plan_dir(&out);
    assert!(
        std::fs::read_dir(&plan)
            .unwrap()
            .flatten()
            .all(|e| !e.file_name().to_string_lossy().contains(".tmp-")),
        "the killed runs' temporary directories are gone after the rerun"
    );

    // a commit killed after the store was moved into place but before it cleaned up: the
    // staging as it was before the commit, and the committed store
    let backup = t.path().join("backup");
    assert!(Command::new("cp")
        .args(["-a".as_ref(), plan.as_os_str(), backup.as_os_str()])
        .status()
        .unwrap()
        .success());
    ptpdata(&["commit".as_ref(), out.as_os_str()]).ok();
    let committed = std::fs::read(out.join("manifest.json")).unwrap();
    std::fs::remove_dir_all(&plan).unwrap();
    std::fs::rename(&backup, &plan).unwrap();
    let c = json(&ptpdata(&["commit".as_ref(), out.as_os_str(), "--json".as_ref()]).ok());
    assert_eq!(c["committed_now"], false, "{c}");
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), committed);
    assert_eq!(data_files(&out), data_files(&single));
    ptpdata(&["validate".as_ref(), out.as_os_str()]).ok();
    assert!(temp_leftovers(t.path()).is_empty());
}

/// `cache --shard I/N` from the command line: the first shard stages, the second completes the
/// entry — the same key and shard files as one process's build — and `cache verify` passes.
#[test]
fn a_cache_built_by_two_shards_is_the_single_process_cache() {
    let t = tmp();
    let src = demo_hdf5(t.path(), 12);
    let (a, b) = (t.path().join("a"), t.path().join("b"));
    for s in [&a, &b] {
        ingest(&src, s, &["--part-mib", "1"]).ok();
    }
    let cache = |store: &Path, extra: &[&str]| {
        let mut args: Vec<std::ffi::OsString> = vec![
            "cache".into(),
            "--encoder".into(),
            "identity".into(),
            "--lowdim-keys".into(),
            "obs.robot0_eef_pos,obs.robot0_gripper_qpos".into(),
            store.into(),
            "--json".into(),
            "-q".into(),
        ];
        args.extend(extra.iter().map(|s| s.into()));
        json(&ptpdata(&args).ok())
    };
    let one = cache(&a, &[]);
    assert_eq!(one["outcome"], "built");
    let s0 = cache(&b, &["--shard", "0/2"]);
    assert_eq!(s0["outcome"], "staged", "{s0}");
    let s1 = cache(&b, &["--shard", "1/2"]);
    assert_eq!(s1["outcome"], "built", "{s1}");
    assert_eq!(s1["key"], one["key"]);
    assert_eq!(
        s0["encoded_frames"].as_u64().unwrap() + s1["encoded_frames"].as_u64().unwrap(),
        one["frames"].as_u64().unwrap()
    );
    let key = one["key"].as_str().unwrap();
    let shards = |store: &Path| {
        let m: Value = serde_json::from_slice(
            &std::fs::read(store.join("cache").join(key).join("manifest.json")).unwrap(),
        )
        .unwrap();
        m["shards"].clone()
    };
    assert_eq!(shards(&a), shards(&b));
    ptpdata(&[
        "cache".as_ref(),
        "verify".as_ref(),
        b.as_os_str(),
        key.as_ref(),
    ])
    .ok();
    assert_eq!(cache(&b, &["--shard", "0/2"])["outcome"], "hit");
}
