//! `ptpdata export`: store → robomimic → store and store → LeRobot v3.0 → store round trips, each
//! checked by an independent oracle (h5py / pyarrow + the ffmpeg CLI).

use std::path::Path;

use crate::lerobot::{check_lerobot, lerobot_fixture};
use crate::util::*;

fn compare(a: &Path, b: &Path, opts: &str) -> String {
    oracle(
        "compare_stores.py",
        &[a.as_os_str(), b.as_os_str(), opts.as_ref()],
        b,
    )
}

fn export(store: &Path, to: &str, out: &Path, extra: &[&str]) -> Out {
    let mut args: Vec<std::ffi::OsString> = vec![
        "export".into(),
        store.into(),
        "--to".into(),
        to.into(),
        out.into(),
        "-q".into(),
    ];
    args.extend(extra.iter().map(|s| s.into()));
    ptpdata(&args)
}

#[test]
fn robomimic_round_trip_is_exact() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let a = d.path().join("a");
    ingest(&src, &a, &[]).ok();
    let h5 = d.path().join("out.hdf5");
    export(&a, "robomimic", &h5, &[]).ok();
    let b = d.path().join("b");
    ingest(&h5, &b, &[]).ok();
    // The re-ingested export equals the original h5py file (values, demo order, masks) …
    check_store(&src, &b, "{}");
    // … and the first store, images exactly, splits included.
    compare(&a, &b, r#"{"splits": true}"#);
    let m = manifest(&b);
    assert_eq!(m["env"]["env_args"]["env_name"], "FixtureEnv");
    // An existing target is refused without --overwrite and left alone.
    let before = std::fs::read(&h5).unwrap();
    let o = export(&a, "robomimic", &h5, &[]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("--overwrite"), "{}", o.stderr);
    assert_eq!(std::fs::read(&h5).unwrap(), before);
    export(&a, "robomimic", &h5, &["--overwrite"]).ok();
}

#[test]
fn lerobot_v3_round_trip_within_codec_tolerance() {
    let d = tmp();
    let src = lerobot_fixture(d.path(), "v30", "good", &[]);
    let a = d.path().join("a");
    ingest(&src, &a, &[]).ok();
    for codec in ["av1", "h264"] {
        let out = d.path().join(format!("lr-{codec}"));
        export(&a, "lerobot-v3", &out, &["--codec", codec]).ok();
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(
            info["features"]["observation.images.cam0"]["info"]["video.codec"],
            codec
        );
        assert_eq!(info["total_frames"], manifest(&a)["num_frames"]);
        assert!(out.join("meta/stats.json").is_file() && out.join("meta/tasks.parquet").is_file());
        // A keyframe (mp4 sync sample) every 2 frames, as LeRobot writes them, so that readers
        // can seek to any episode of the concatenated file.
        let video = out.join("videos/observation.images.cam0/chunk-000/file-000.mp4");
        let probe = std::process::Command::new("ffprobe")
            .args([
                "-v",
                "error",
                "-select_streams",
                "v:0",
                "-show_entries",
                "packet=flags",
                "-of",
                "csv",
            ])
            .arg(&video)
            .output()
            .expect("ffprobe runs");
        let flags = String::from_utf8_lossy(&probe.stdout);
        let (keys, packets) = (
            flags.lines().filter(|l| l.contains('K')).count(),
            flags.lines().count(),
        );
        assert!(
            packets > 0 && keys * 2 >= packets,
            "{codec}: {keys} keyframes in {packets} packets"
        );
        let b = d.path().join(format!("b-{codec}"));
        ingest(&out, &b, &[]).ok();
        // What we decode is what the ffmpeg CLI decodes, frame for frame …
        check_lerobot(&out, &b, "{}");
        // … low-dim values and tasks survive exactly, images within the codec's error.
        let rep = compare(
            &a,
            &b,
            r#"{"image_tol": 3.0, "image_max": 48, "splits": true}"#,
        );
        eprintln!("{codec}: {rep}");
        let (ma, mb) = (manifest(&a), manifest(&b));
        assert_eq!(ma["env"]["lerobot"]["tasks"], mb["env"]["lerobot"]["tasks"]);
    }
    // A LeRobot-origin store exported to robomimic gets robomimic's names.
    let h5 = d.path().join("lr.hdf5");
    export(&a, "robomimic", &h5, &[]).ok();
    let c = d.path().join("c");
    ingest(&h5, &c, &[]).ok();
    compare(
        &a,
        &c,
        r#"{"rename": {"action": "actions", "next.reward": "rewards", "next.done": "dones",
            "observation.state": "obs.state", "observation.images.cam0": "obs.cam0",
            "observation.images.cam1": "obs.cam1"}}"#,
    );
}

#[test]
fn export_of_a_missing_store_fails_and_writes_nothing() {
    let d = tmp();
    let out = d.path().join("x");
    let o = export(&d.path().join("nope"), "lerobot-v3", &out, &[]);
    assert_eq!(o.code, 2);
    assert!(!out.exists());
    let leftovers: Vec<_> = std::fs::read_dir(d.path()).unwrap().flatten().collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

/// `export --names lerobot` writes what LeRobot's policies look for, and the real `lerobot`
/// package (0.6.1, its own Python 3.12 venv made by scripts/setup.sh --dev) loads it: policy features
/// STATE / ACTION / VISUAL, `observation.state` the store's low-dim observations concatenated,
/// `action` the actions, frames decoded, `delta_timestamps` windows padded at the episode end.
#[test]
fn lerobot_names_export_loads_in_the_real_lerobot() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let a = d.path().join("a");
    ingest(&src, &a, &[]).ok();
    let out = d.path().join("lr");
    export(
        &a,
        "lerobot-v3",
        &out,
        &["--names", "lerobot", "--codec", "h264"],
    )
    .ok();
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    let f = &info["features"];
    for k in [
        "observation.state",
        "action",
        "observation.images.agentview",
        "observation.images.robot0_eye_in_hand",
        "next.reward",
        "next.done",
        "states",
    ] {
        assert!(f.get(k).is_some(), "info.json lacks {k}: {f}");
    }
    assert!(f.get("obs.agentview_image").is_none() && f.get("actions").is_none());
    let names: Vec<&str> = f["observation.state"]["names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    // The int and float observations in store order (the bool flag and the simulator state
    // stay out), each element named.
    assert_eq!(names.first(), Some(&"ints_int16_0"), "{names:?}");
    assert!(
        names.contains(&"robot0_eef_pos_2") && names.contains(&"object_9"),
        "{names:?}"
    );
    assert_eq!(
        f["observation.state"]["shape"],
        serde_json::json!([names.len()])
    );
    assert_eq!(f["observation.state"]["dtype"], "float32");
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(
        stats["observation.state"]["mean"].as_array().unwrap().len(),
        names.len()
    );
    // The real LeRobot.
    let lerobot = repo().join(".cache/venv-lerobot/bin/python");
    assert!(
        lerobot.exists(),
        "{} not found: scripts/setup.sh --dev (which scripts/test.sh runs) makes the LeRobot venv",
        lerobot.display()
    );
    let o = run(std::process::Command::new(&lerobot)
        .arg(repo().join("tests/e2e/py/check_lerobot_names.py"))
        .arg(&out)
        .arg(&a));
    assert_eq!(
        o.code, 0,
        "LeRobot rejected the export:\n{}\n{}",
        o.stdout, o.stderr
    );
    eprintln!("{}", o.stdout);
    // --names is a LeRobot-export option.
    let o = export(
        &a,
        "robomimic",
        &d.path().join("x.hdf5"),
        &["--names", "lerobot"],
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("--names"), "{}", o.stderr);
}
