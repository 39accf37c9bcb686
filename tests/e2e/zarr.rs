//! Diffusion Policy zarr replay buffers written by zarr-python 2: every codec DP and zarr use by
//! default (Blosc zstd/lz4 with no/byte/bit shuffle, zstd, zlib, none), chunks split on several
//! axes, big-endian dtypes, a missing chunk (fill value) — and the bad ones.

use crate::util::*;

#[test]
fn replay_buffer_matches_zarr_python() {
    let d = tmp();
    let src = d.path().join("pusht.zarr");
    py(
        "zarr_buffer.py",
        &["make".as_ref(), src.as_os_str(), "good".as_ref()],
    )
    .ok();
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    let o = py(
        "zarr_buffer.py",
        &["check".as_ref(), src.as_os_str(), store.as_os_str()],
    );
    assert!(
        o.code == 0 && o.stdout.starts_with("OK 4 episodes, 83 frames, 6 arrays"),
        "{}\n{}",
        o.stdout,
        o.stderr
    );
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let m = manifest(&store);
    assert_eq!(m["sources"][0]["format"], "zarr");
    let kind = |n: &str| {
        m["features"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == n)
            .unwrap()["kind"]
            .clone()
    };
    assert_eq!(kind("img"), "image");
    assert_eq!(kind("action"), "action");
    assert_eq!(kind("state"), "state");
    // --obs-keys keeps the named arrays and the actions
    let store2 = d.path().join("store2");
    ingest(
        &src,
        &store2,
        &["--format", "zarr", "--obs-keys", "img,state"],
    )
    .ok();
    let names: Vec<String> = manifest(&store2)["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(names, ["action", "img", "state"]);
}

#[test]
fn bad_replay_buffers_fail_clearly_and_write_nothing() {
    let d = tmp();
    for (variant, want) in [
        ("bad_ends", "meta/episode_ends: expected strictly increasing cumulative ends (episode 2 ends at 40, the one before at 40)"),
        ("short_array", "data/short: expected 83 rows (meta/episode_ends[-1]), found 82"),
        ("filters", "filters: expected no filters"),
    ] {
        let src = d.path().join(format!("{variant}.zarr"));
        py("zarr_buffer.py", &["make".as_ref(), src.as_os_str(), variant.as_ref()]).ok();
        let store = d.path().join("out");
        let o = ingest(&src, &store, &[]);
        assert_eq!(o.code, 2, "{variant}: {}", o.stderr);
        assert!(o.stderr.contains(want), "{variant}: wanted {want:?} in\n{}", o.stderr);
        assert!(!store.exists() && temp_leftovers(d.path()).is_empty());
    }
    // a damaged chunk names its file
    let src = d.path().join("good.zarr");
    py(
        "zarr_buffer.py",
        &["make".as_ref(), src.as_os_str(), "good".as_ref()],
    )
    .ok();
    std::fs::write(src.join("data/img/1.0.0.0"), b"not blosc").unwrap();
    let o = ingest(&src, &d.path().join("out"), &[]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("data/img/1.0.0.0: chunk: expected a Blosc frame"),
        "{}",
        o.stderr
    );
    assert!(!d.path().join("out").exists());
}
