//! The second hardening round (issue 34): what an outside battery found around the first one.
//! Each test here failed before its fix:
//! - a disk that fills inside a frame part ended ingest in a hang (the part reader blocked in
//!   `send` after the encoder had returned its error); now every stage — fresh ingest, append,
//!   cache build, export — ends with an error, the lock released and no temporary directory;
//! - a LeRobot episode length the data files cannot hold was allocated before it was checked
//!   (an abort), a negative one printed a panic;
//! - feature names such as `../../../x` were accepted and an export wrote outside its folder;
//! - LeRobot path templates with `..` or an absolute path read files outside the dataset;
//! - MCAP let NaN/Inf through where the other sources refuse them;
//! - a FIFO or `/dev/zero` given as an input, a mapping or a zarr chunk blocked or grew forever.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::lerobot::lerobot_fixture;
use crate::util::*;

/// How a command in a mount namespace of its own can mount a tmpfs: as root (`unshare -m`, as
/// in CI) or in a user namespace (`unshare -rm`); `None` where neither is allowed.
fn unshare_args() -> Option<&'static [&'static str]> {
    for args in [&["-m"][..], &["-r", "-m"][..]] {
        let ok = Command::new("unshare")
            .args(args)
            .args([
                "sh",
                "-c",
                "d=$(mktemp -d) && mount -t tmpfs -o size=64k tmpfs $d",
            ])
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Some(args);
        }
    }
    None
}

/// [`unshare_args`], or `None` after saying the test is skipped — never in CI, where a test that
/// cannot run is a failure.
fn namespace_or_skip() -> Option<&'static [&'static str]> {
    let a = unshare_args();
    if a.is_none() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must be able to mount a file system in a namespace of its own (unshare -m)"
        );
        eprintln!("skipped: no mount namespace can be made here (unshare -m / -rm refused)");
    }
    a
}

/// What a command did on a small file system.
struct SmallFs {
    /// The command's exit code (124 when `timeout` stopped it: a hang).
    code: i32,
    stderr: String,
    /// `ls -A` of the file system after the command.
    listing: Vec<String>,
    /// Exit code of the check run after the command (e.g. `validate` of the old store), if any.
    after: Option<i32>,
}

/// Runs `ptpdata ARGS` (where `@` stands for the mount point) with a tmpfs of `size` bytes
/// mounted at `dir/mnt`, after copying `seed` (a store) into it as `@/store` when given; then
/// `ptpdata AFTER…` when given. The mount lives in a namespace of its own and ends with it.
fn on_small_fs(
    dir: &Path,
    size: u64,
    seed: Option<&Path>,
    args: &[&str],
    after: Option<&[&str]>,
) -> SmallFs {
    let unshare = unshare_args().expect("checked by the caller");
    let mnt = dir.join("mnt");
    std::fs::create_dir_all(&mnt).unwrap();
    let res = dir.join("result");
    let _ = std::fs::remove_dir_all(&res);
    std::fs::create_dir_all(&res).unwrap();
    let q = |s: &str| format!("'{}'", s.replace('\'', "'\\''"));
    let sub = |a: &[&str]| -> String {
        a.iter()
            .map(|s| q(&s.replace('@', mnt.to_str().unwrap())))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let bin = env!("CARGO_BIN_EXE_ptpdata");
    let mut script = format!(
        "mount -t tmpfs -o size={size} tmpfs {m} || exit 90\n",
        m = q(mnt.to_str().unwrap())
    );
    if let Some(s) = seed {
        script += &format!(
            "cp -a {} {}/store || exit 91\n",
            q(s.to_str().unwrap()),
            q(mnt.to_str().unwrap())
        );
    }
    script += &format!(
        "timeout 60 {bin} {} >{r}/stdout 2>{r}/stderr; echo $? >{r}/code\n",
        sub(args),
        bin = q(bin),
        r = q(res.to_str().unwrap())
    );
    script += &format!(
        "ls -A {m} >{r}/listing\n",
        m = q(mnt.to_str().unwrap()),
        r = q(res.to_str().unwrap())
    );
    if let Some(a) = after {
        script += &format!(
            "{bin} {} >/dev/null 2>&1; echo $? >{r}/after\n",
            sub(a),
            bin = q(bin),
            r = q(res.to_str().unwrap())
        );
    }
    let st = Command::new("unshare")
        .args(unshare)
        .args(["sh", "-c", &script])
        .status()
        .unwrap();
    assert!(st.success(), "the small-file-system script failed: {st:?}");
    let read = |n: &str| std::fs::read_to_string(res.join(n)).unwrap_or_default();
    SmallFs {
        code: read("code").trim().parse().unwrap_or(-1),
        stderr: read("stderr"),
        listing: read("listing").lines().map(String::from).collect(),
        after: after.map(|_| read("after").trim().parse().unwrap_or(-1)),
    }
}

/// Sizes of a file system from almost nothing up to room for `need` bytes, so that the disk
/// fills at each stage in turn (the temporary directory, the frame parts, the episode table,
/// the statistics, the manifest).
fn sizes(base: u64, need: u64) -> Vec<u64> {
    let mut v = vec![base + (16 << 10), base + (256 << 10)];
    for f in [0.25, 0.5, 0.75, 0.9, 0.97, 0.995, 1.0, 1.02] {
        v.push(base + (need as f64 * f) as u64);
    }
    v
}

fn dir_bytes(p: &Path) -> u64 {
    let mut n = 0;
    for e in std::fs::read_dir(p).unwrap().flatten() {
        let m = e.metadata().unwrap();
        n += if m.is_dir() {
            dir_bytes(&e.path())
        } else {
            m.len().div_ceil(4096) * 4096
        };
    }
    n + 4096
}

fn clean_failure(what: &str, r: &SmallFs) {
    assert_ne!(
        r.code, 124,
        "{what}: hung (stopped by timeout)\n{}",
        r.stderr
    );
    assert!(
        r.code == 0 || r.code == 2,
        "{what}: exit {} (expected 0, or 2 with a message)\n{}",
        r.code,
        r.stderr
    );
    assert!(!r.stderr.contains("panicked"), "{what}: {}", r.stderr);
    if r.code == 2 {
        assert!(
            r.stderr.contains("No space left") || r.stderr.contains("os error 28"),
            "{what}: the error should say the disk is full: {}",
            r.stderr
        );
    }
    let tmp: Vec<&String> = r.listing.iter().filter(|n| n.contains(".tmp-")).collect();
    assert!(
        tmp.is_empty(),
        "{what}: temporary directories left: {tmp:?}"
    );
}

/// Item 1: no stage hangs on a full disk; each ends with a clean error (or succeeds where the
/// room sufficed), releases the lock, leaves no temporary directory, and an append or a cache
/// build leaves the store it started from valid.
#[test]
fn a_full_disk_ends_every_stage_with_an_error_not_a_hang() {
    if namespace_or_skip().is_none() {
        return;
    }
    let d = tmp();
    // The hang needs the encoder to fail while the reader waits to hand over the next episode:
    // a frame part of more than one 64 MiB row group (rows are written when a group is full),
    // so the disk fills at the first group's write with episodes still to come.
    let huge = fixture(d.path(), "noise_images_huge");
    let huge_store = d.path().join("huge");
    ingest(&huge, &huge_store, &[]).ok();
    let huge_need = dir_bytes(&huge_store);
    let src = fixture(d.path(), "noise_images");
    let full = d.path().join("full");
    ingest(&src, &full, &["--part-mib", "1"]).ok();
    let need = dir_bytes(&full);

    // Fresh ingest: the big part (the hang of the report) at sizes up to past the first row
    // group, then the small store in one part and in 1 MiB parts on two workers at every stage.
    let mut failed = 0;
    let runs = [16u64 << 10, 8 << 20, 32 << 20, 60 << 20, 80 << 20]
        .into_iter()
        .map(|s| (s, &huge, "256"))
        .chain(
            sizes(0, need)
                .into_iter()
                .flat_map(|s| [(s, &src, "256"), (s, &src, "1")]),
        );
    for (size, input, part_mib) in runs {
        let r = on_small_fs(
            d.path(),
            size,
            None,
            &[
                "ingest",
                input.to_str().unwrap(),
                "--out",
                "@/st",
                "-q",
                "--part-mib",
                part_mib,
                "--threads",
                "2",
            ],
            None,
        );
        clean_failure(
            &format!(
                "ingest of {} on {size} bytes, {part_mib} MiB parts",
                input.display()
            ),
            &r,
        );
        if r.code == 2 {
            failed += 1;
            assert!(
                !r.listing.iter().any(|n| n == "st"),
                "a failed ingest left a store: {:?}",
                r.listing
            );
        }
    }
    assert!(failed >= 15, "most sizes are too small for the store");

    // Append: the store is copied in, the room after it is too small for the new version (the
    // big part again, then the small store at every stage).
    let appends = [1u64 << 20, 40 << 20, 70 << 20]
        .into_iter()
        .map(|extra| (huge_need + extra, &huge, &huge_store))
        .chain(sizes(need, need).into_iter().map(|s| (s, &src, &full)));
    for (size, input, seed) in appends {
        let r = on_small_fs(
            d.path(),
            size,
            Some(seed),
            &[
                "ingest",
                input.to_str().unwrap(),
                "--out",
                "@/store",
                "-q",
                "--append",
            ],
            Some(&["validate", "@/store"]),
        );
        clean_failure(&format!("append on {size} bytes"), &r);
        assert_eq!(r.after, Some(0), "the store is valid after a failed append");
    }

    // Cache build (identity over the low-dim features) with the store filling the disk.
    for extra in [0u64, 4 << 10, 16 << 10, 64 << 10] {
        let r = on_small_fs(
            d.path(),
            need + extra,
            Some(&full),
            &[
                "cache",
                "--encoder",
                "identity",
                "@/store",
                "--lowdim-keys",
                "obs.robot0_eef_pos",
            ],
            Some(&["validate", "@/store"]),
        );
        clean_failure(&format!("cache build with {extra} bytes free"), &r);
        assert_eq!(
            r.after,
            Some(0),
            "the store is valid after a failed cache build"
        );
    }

    // Exports onto a small disk: robomimic HDF5 and LeRobot v3.0 (video).
    for (to, out) in [("robomimic", "@/x.hdf5"), ("lerobot-v3", "@/lr")] {
        for size in [16u64 << 10, 256 << 10, 1 << 20] {
            let r = on_small_fs(
                d.path(),
                size,
                None,
                &["export", full.to_str().unwrap(), "--to", to, out, "-q"],
                None,
            );
            clean_failure(&format!("export --to {to} on {size} bytes"), &r);
            assert_eq!(r.code, 2, "{to} on {size} bytes: {}", r.stderr);
        }
    }
}

/// Ingests `src` and expects exit 2 with every needle in the message, no panic, nothing written.
fn refused(dir: &Path, src: &Path, extra: &[&str], needles: &[&str]) -> String {
    let out: PathBuf = dir.join("refused-store");
    let o = ingest(src, &out, extra);
    assert_eq!(o.code, 2, "expected exit 2\n{}\n{}", o.stdout, o.stderr);
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    for n in needles {
        assert!(
            o.stderr.contains(n),
            "message should contain {n:?}: {}",
            o.stderr
        );
    }
    assert!(!out.exists(), "nothing may be written on failure");
    o.stderr
}

/// A ROS 2 recording of mcap_robot.py's `variant` and a mapping file of `features` (the JSON
/// list's entries) in `dir`: (recording, mapping).
fn mcap_with_mapping(dir: &Path, variant: &str, features: &str) -> (PathBuf, PathBuf) {
    let bag = dir.join(format!("{variant}.mcap"));
    py(
        "mcap_robot.py",
        &["make".as_ref(), bag.as_os_str(), variant.as_ref()],
    )
    .ok();
    let mapping = dir.join(format!("{variant}-map.json"));
    std::fs::write(
        &mapping,
        format!(r#"{{"fps": 10, "features": [{features}]}}"#),
    )
    .unwrap();
    (bag, mapping)
}

fn mutate(root: &Path, what: &str, value: &str) {
    py(
        "mutate_lerobot.py",
        &[root.as_os_str(), what.as_ref(), value.as_ref()],
    )
    .ok();
}

/// Item 2: an episode length that the data files cannot hold is an error naming the file and
/// the episode, before any allocation; a negative one is an error, not a panic.
#[test]
fn lerobot_lengths_are_checked_before_anything_is_allocated() {
    let d = tmp();
    for version in ["v30", "v21"] {
        for (len, needles) in [
            ("56000000000000", vec!["56000000000000 rows", "episode 0"]),
            ("10000000", vec!["10000000 rows", "episode 0"]),
            ("-1", vec!["-1"]),
        ] {
            let src = lerobot_fixture(d.path(), version, "good", &["2", "64x64", "1"]);
            mutate(&src, "length", len);
            let err = refused(d.path(), &src, &[], &needles);
            assert!(!err.contains("memory allocation"), "{err}");
            std::fs::remove_dir_all(&src).unwrap();
        }
    }
}

/// Item 4: LeRobot path templates that lead outside the dataset are refused by name.
#[test]
fn lerobot_templates_cannot_leave_the_dataset() {
    let d = tmp();
    let outside = d.path().join("outside.parquet");
    std::fs::write(&outside, b"not for ptpdata").unwrap();
    for version in ["v30", "v21"] {
        for (key, tpl) in [
            ("data_path", "../outside.parquet".to_string()),
            ("data_path", outside.display().to_string()),
            ("video_path", "videos/../../{video_key}.mp4".to_string()),
        ] {
            let src = lerobot_fixture(d.path(), version, "good", &["2", "64x64", "1"]);
            mutate(&src, key, &tpl);
            refused(
                d.path(),
                &src,
                &[],
                &[key, "inside the dataset folder", "info.json"],
            );
            std::fs::remove_dir_all(&src).unwrap();
        }
    }
}

/// Item 3: names that could leave a folder are refused at ingest, from every source that lets
/// a file choose them (LeRobot's info.json, an MCAP mapping, an HDF5 key).
#[test]
fn hostile_feature_names_are_refused_at_ingest() {
    let d = tmp();
    for name in ["../../../x", ".hidden", "a..b"] {
        let src = lerobot_fixture(d.path(), "v30", "good", &["2", "64x64", "1"]);
        mutate(&src, "rename", name);
        refused(
            d.path(),
            &src,
            &[],
            &[&format!("feature {name:?}"), "not a path"],
        );
        std::fs::remove_dir_all(&src).unwrap();
    }
    // MCAP: the mapping names the features.
    let (bag, mapping) = mcap_with_mapping(
        d.path(),
        "ros2",
        r#"{"name": "observation.state", "topic": "/joint_states", "field": "position"},
  {"name": "../../../x", "topic": "/camera/png"}"#,
    );
    refused(
        d.path(),
        &bag,
        &["--mapping", mapping.to_str().unwrap()],
        &["feature \"../../../x\""],
    );
    // A dataset name given on the command line.
    let src = fixture(d.path(), "good");
    refused(d.path(), &src, &["--name", "../up"], &["dataset name"]);
}

/// Item 8: MCAP values that are NaN are refused as the other sources refuse them, and ingested
/// with --allow-nonfinite.
#[test]
fn mcap_refuses_nan_unless_allowed() {
    let d = tmp();
    let (bag, mapping) = mcap_with_mapping(
        d.path(),
        "ros2_nan",
        r#"{"name": "observation.state", "topic": "/joint_states", "field": "position"},
  {"name": "action", "topic": "/cmd", "field": "data"}"#,
    );
    let m = mapping.to_str().unwrap();
    let err = refused(
        d.path(),
        &bag,
        &["--mapping", m],
        &[
            "NaN or Inf",
            "observation.state",
            "/joint_states",
            "--allow-nonfinite",
        ],
    );
    assert!(err.contains(bag.to_str().unwrap()), "{err}");
    let store = d.path().join("allowed");
    ingest(&bag, &store, &["--mapping", m, "--allow-nonfinite"]).ok();
    assert_eq!(manifest(&store)["allow_nonfinite"], true);
}

/// Item 7: inputs that are not regular files are refused by name instead of read without end.
#[test]
fn special_files_are_refused_by_name() {
    let d = tmp();
    // A FIFO as the input.
    let fifo = d.path().join("pipe.hdf5");
    let st = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(st.success());
    let o = ingest(&fifo, &d.path().join("s"), &[]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("a FIFO"), "{}", o.stderr);
    // /dev/zero as an MCAP mapping.
    let bag = d.path().join("ros2.mcap");
    py(
        "mcap_robot.py",
        &["make".as_ref(), bag.as_os_str(), "ros2".as_ref()],
    )
    .ok();
    let o = ingest(&bag, &d.path().join("s"), &["--mapping", "/dev/zero"]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("/dev/zero") && o.stderr.contains("character device"),
        "{}",
        o.stderr
    );
    // A LeRobot info.json that is a FIFO.
    let src = lerobot_fixture(d.path(), "v21", "good", &["2", "64x64", "1"]);
    let info = src.join("meta/info.json");
    std::fs::remove_file(&info).unwrap();
    assert!(Command::new("mkfifo")
        .arg(&info)
        .status()
        .unwrap()
        .success());
    let o = ingest(&src, &d.path().join("s"), &["--format", "lerobot"]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("a FIFO"), "{}", o.stderr);
}

/// Smaller: an export to a dangling symbolic link is refused by name and leaves nothing (it
/// used to leave `.NAME.tmp-*` behind).
#[test]
fn an_export_to_a_dangling_symlink_is_refused_and_leaves_nothing() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    let out_dir = d.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    for (to, name) in [("lerobot-v3", "lr"), ("robomimic", "x.hdf5")] {
        let link = out_dir.join(name);
        std::os::unix::fs::symlink(d.path().join("nowhere"), &link).unwrap();
        let o = ptpdata(&[
            "export".as_ref(),
            store.as_os_str(),
            "--to".as_ref(),
            to.as_ref(),
            link.as_os_str(),
            "-q".as_ref(),
        ]);
        assert_eq!(o.code, 2, "{to}: {}", o.stderr);
        assert!(o.stderr.contains("symbolic link"), "{}", o.stderr);
        assert!(
            temp_leftovers(&out_dir).is_empty(),
            "{:?}",
            temp_leftovers(&out_dir)
        );
        std::fs::remove_file(&link).unwrap();
    }
}

/// Smaller: a store that is a mount point (a read-only bind mount, say) said "Device or resource
/// busy (os error 16)" twice over when appended to; now the writer says why before any work,
/// and a read-only one reads as before while a cache build names the read-only file system
/// once.
#[test]
fn a_store_that_is_a_mount_point_is_refused_by_name() {
    let Some(unshare) = namespace_or_skip() else {
        return;
    };
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    let (b, s, h) = (
        env!("CARGO_BIN_EXE_ptpdata"),
        store.to_str().unwrap(),
        src.to_str().unwrap(),
    );
    let r = d.path().join("r");
    std::fs::create_dir(&r).unwrap();
    let r_ = r.to_str().unwrap();
    let script = format!(
        "mount --bind '{s}' '{s}' && mount -o remount,bind,ro '{s}' '{s}' || exit 90
'{b}' ingest '{h}' --out '{s}' -q --append 2>'{r_}/append'; echo $? >'{r_}/append.code'
'{b}' sample '{s}' --show 1 >/dev/null 2>'{r_}/sample'; echo $? >'{r_}/sample.code'
'{b}' cache --encoder identity '{s}' --lowdim-keys obs.robot0_eef_pos >/dev/null 2>'{r_}/cache'; echo $? >'{r_}/cache.code'"
    );
    let st = Command::new("unshare")
        .args(unshare)
        .args(["sh", "-c", &script])
        .status()
        .unwrap();
    assert!(st.success(), "{st:?}");
    let read = |n: &str| std::fs::read_to_string(r.join(n)).unwrap();
    assert_eq!(read("append.code").trim(), "2");
    assert!(
        read("append").contains("is a mount point"),
        "{}",
        read("append")
    );
    assert_eq!(read("sample.code").trim(), "0", "{}", read("sample"));
    assert_eq!(read("cache.code").trim(), "2");
    let c = read("cache");
    assert_eq!(c.matches("Read-only file system").count(), 1, "{c}");
    // Outside the namespace the store is untouched.
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
}
