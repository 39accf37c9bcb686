//! LeRobot v2.1 / v3.0 ingest: the real G1 dataset (with its missing videos), datasets the tests
//! write with pyarrow + the ffmpeg CLI (AV1, H.264, PNG images), and the bad inputs.

use std::path::{Path, PathBuf};

use crate::util::*;

/// Writes a LeRobot dataset with make_lerobot.py (see its docstring for the variants).
pub fn lerobot_fixture(dir: &Path, version: &str, variant: &str, extra: &[&str]) -> PathBuf {
    let p = dir.join(format!("{version}-{variant}"));
    let mut args: Vec<std::ffi::OsString> = vec![p.clone().into(), version.into(), variant.into()];
    args.extend(extra.iter().map(|s| s.into()));
    py("make_lerobot.py", &args).ok();
    p
}

/// Checks a store against its LeRobot source with the pyarrow + ffmpeg CLI oracle.
pub fn check_lerobot(src: &Path, store: &Path, opts: &str) -> String {
    oracle(
        "check_lerobot.py",
        &[src.as_os_str(), store.as_os_str(), opts.as_ref()],
        store,
    )
}

#[test]
fn generated_v30_and_v21_with_av1_h264_and_png_match_the_oracle() {
    let d = tmp();
    for (version, variant, extra) in [
        ("v30", "good", &[][..]),
        ("v21", "good", &[][..]),
        ("v30", "good", &["3", "48x64", "1", "h264"][..]),
        ("v30", "png", &[][..]),
        ("v21", "png", &[][..]),
    ] {
        let src = lerobot_fixture(d.path(), version, variant, extra);
        let store = d
            .path()
            .join(format!("{version}-{variant}-{}.store", extra.len()));
        ingest(&src, &store, &[]).ok();
        ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
        let out = check_lerobot(&src, &store, "{}");
        assert!(!out.contains(" 0 camera frames"), "{out}");
        let m = manifest(&store);
        assert_eq!(m["fps"], 10.0);
        assert_eq!(m["num_episodes"], 3);
        assert_eq!(m["splits"]["train"], 3);
        assert_eq!(m["sources"][0]["format"], "lerobot");
        let kinds: Vec<(String, String)> = m["features"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                (
                    f["name"].as_str().unwrap().into(),
                    f["kind"].as_str().unwrap().into(),
                )
            })
            .collect();
        assert!(kinds.contains(&("action".into(), "action".into())));
        assert!(kinds.contains(&("observation.state".into(), "state".into())));
        assert!(kinds.contains(&("observation.images.cam0".into(), "image".into())));
        assert!(kinds.contains(&("next.reward".into(), "reward".into())));
        // CHW in info.json → HWC in the store
        let cam = m["features"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == "observation.images.cam0")
            .unwrap();
        let hw = if extra.is_empty() { [64, 64] } else { [48, 64] };
        assert_eq!(cam["shape"], serde_json::json!([hw[0], hw[1], 3]));
    }
}

#[test]
fn real_g1_v21_reports_missing_videos_and_ingests_what_is_there() {
    let d = tmp();
    let src = testdata("lerobot/v21-g1");
    let store = d.path().join("g1");
    // 96 of its 100 videos are absent: a clear error, nothing written.
    let o = ingest(&src, &store, &[]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("episode_000000.mp4") && o.stderr.contains("96 episode(s)"),
        "{}",
        o.stderr
    );
    assert!(o.stderr.contains("--skip-missing-video"), "{}", o.stderr);
    assert!(!store.exists() && temp_leftovers(d.path()).is_empty());

    // The four with videos: every frame equals the ffmpeg CLI's decoding.
    let o = ingest(&src, &store, &["--skip-missing-video"]).ok();
    assert!(o.stderr.contains("96 episode(s) skipped"), "{}", o.stderr);
    let m = manifest(&store);
    assert_eq!(m["num_episodes"], 4);
    assert_eq!(m["num_frames"], 393 + 343 + 357 + 290);
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let out = check_lerobot(&src, &store, "{}");
    assert!(out.contains("1383 camera frames"), "{out}");

    // Without cameras: all 100 episodes, 35,965 frames; names were a nested list.
    let store2 = d.path().join("g1-novideo");
    ingest(&src, &store2, &["--no-video"]).ok();
    let m = manifest(&store2);
    assert_eq!(m["num_episodes"], 100);
    assert_eq!(m["num_frames"], 35965);
    assert_eq!(m["fps"], 30.0);
    assert_eq!(m["env"]["lerobot"]["robot_type"], "Unitree_G1_Inspire");
    check_lerobot(&src, &store2, r#"{"no_video": true}"#);
}

#[test]
fn bad_lerobot_inputs_fail_clearly_and_write_nothing() {
    let d = tmp();
    let cases: Vec<(PathBuf, &str)> = vec![
        (
            lerobot_fixture(d.path(), "v30", "short_video", &[]),
            "shorter than the episode",
        ),
        (
            lerobot_fixture(d.path(), "v21", "short_video", &[]),
            "shorter than the episode",
        ),
        (
            lerobot_fixture(d.path(), "v30", "bad_features", &[]),
            "column \"observation.state\": expected 7 values of float32 per frame",
        ),
        (
            lerobot_fixture(d.path(), "v21", "bad_features", &[]),
            "column \"observation.state\": expected 7 values of float32 per frame",
        ),
        (
            lerobot_fixture(d.path(), "v30", "empty_info", &[]),
            "meta/info.json: file: expected LeRobot's info.json; the file is empty",
        ),
        (
            lerobot_fixture(d.path(), "v21", "empty_episodes", &[]),
            "episodes.jsonl: file: expected LeRobot's episodes.jsonl; the file has no records",
        ),
        (
            lerobot_fixture(d.path(), "v30", "empty_episodes", &[]),
            "expected at least one episode",
        ),
        (
            lerobot_fixture(d.path(), "v21", "fps_zero", &["1"]),
            "meta/info.json: fps: expected a positive frame rate, found 0",
        ),
        (
            lerobot_fixture(d.path(), "v30", "fps_negative", &["1"]),
            "fps: expected a positive frame rate, found -30",
        ),
        (
            lerobot_fixture(d.path(), "v21", "nan_timestamp", &["1"]),
            "episode 0 row 5: timestamp: expected a finite timestamp of at least 0 s, found NaN",
        ),
        (
            testdata("lerobot/meta-only-v30-apple-storage"),
            "chunk-XXX/file-XXX.parquet files (LeRobot v3.0 episode table); none found",
        ),
        (
            testdata("lerobot/meta-only-v21-apple-storage"),
            "missing video for episode 0",
        ),
    ];
    for (src, want) in cases {
        let store = d.path().join("out");
        let o = ingest(&src, &store, &[]);
        assert_eq!(o.code, 2, "{}: {}", src.display(), o.stderr);
        assert!(
            o.stderr.contains(want),
            "{}: wanted {want:?} in\n{}",
            src.display(),
            o.stderr
        );
        assert!(!store.exists(), "{}", src.display());
        assert!(temp_leftovers(d.path()).is_empty());
    }
    // Meta-only v2.1 without cameras: the data files are what is missing, named.
    let src = testdata("lerobot/meta-only-v21-apple-storage");
    let o = ingest(&src, &d.path().join("out"), &["--no-video"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("episode_000000.parquet") && o.stderr.contains("does not exist"),
        "{}",
        o.stderr
    );
}
