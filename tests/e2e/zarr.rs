//! Diffusion Policy zarr replay buffers written by zarr-python 2: every codec DP and zarr use by
//! default (Blosc zstd/lz4 with no/byte/bit shuffle, zstd, zlib, none), chunks split on several
//! axes, big-endian dtypes, a missing chunk (fill value) — and the bad ones.

use std::path::Path;

use crate::util::*;

/// `zarr_buffer.py make PATH VARIANT`: a replay buffer written by zarr-python 2.
fn make_buffer(path: &Path, variant: &str) {
    py(
        "zarr_buffer.py",
        &["make".as_ref(), path.as_os_str(), variant.as_ref()],
    )
    .ok();
}

/// The store equals zarr-python 2's reading of the "good" buffer (or its zip twin).
fn check_buffer(src: &Path, store: &Path) {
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
}

#[test]
fn replay_buffer_matches_zarr_python() {
    let d = tmp();
    let src = d.path().join("pusht.zarr");
    make_buffer(&src, "good");
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    check_buffer(&src, &store);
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
        make_buffer(&src, variant);
        let store = d.path().join("out");
        let o = ingest(&src, &store, &[]);
        assert_eq!(o.code, 2, "{variant}: {}", o.stderr);
        assert!(o.stderr.contains(want), "{variant}: wanted {want:?} in\n{}", o.stderr);
        assert!(!store.exists() && temp_leftovers(d.path()).is_empty());
    }
    // a damaged chunk names its file
    let src = d.path().join("good.zarr");
    make_buffer(&src, "good");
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

#[test]
fn float_images_are_recognised_uint8_when_lossless_float_otherwise() {
    let d = tmp();
    let src = d.path().join("f.zarr");
    make_buffer(&src, "float_images");
    let store = d.path().join("store");
    let o = ingest(&src, &store, &["--json"]).ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let w = j["warnings"].to_string();
    assert!(
        w.contains("data/img_f: float32 images holding only integers 0-255 are stored as uint8"),
        "{w}"
    );
    assert!(
        w.contains("data/depth: float32 images with values other than the integers 0-255 are stored as float32 images"),
        "{w}"
    );
    let m = manifest(&store);
    let feat = |n: &str| {
        m["features"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == n)
            .unwrap()
            .clone()
    };
    assert_eq!(feat("img_f")["dtype"], "uint8");
    assert_eq!(feat("img_f")["kind"], "image");
    assert_eq!(feat("depth")["dtype"], "float32");
    assert_eq!(feat("depth")["kind"], "image");
    // values (the uint8 copy equals the float source), per-channel float statistics
    let o = py(
        "zarr_buffer.py",
        &["check".as_ref(), src.as_os_str(), store.as_os_str()],
    );
    assert!(
        o.code == 0 && o.stdout.starts_with("OK"),
        "{}\n{}",
        o.stdout,
        o.stderr
    );
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    // integers in the first and last chunks but not in a middle one: refused, naming the value
    let src = d.path().join("m.zarr");
    py(
        "zarr_buffer.py",
        &[
            "make".as_ref(),
            src.as_os_str(),
            "float_images_mixed".as_ref(),
        ],
    )
    .ok();
    let out = d.path().join("store-m");
    let o = ingest(&src, &out, &[]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("data/img_f") && o.stderr.contains("is 12.5"),
        "{}",
        o.stderr
    );
    assert!(!out.exists());
}

#[test]
fn a_100k_wide_feature_ingests_in_bounded_memory() {
    let d = tmp();
    let src = d.path().join("wide.zarr");
    make_buffer(&src, "wide");
    let store = d.path().join("store");
    let o = ingest(&src, &store, &["--json"]).ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let rss = j["peak_rss_mib"].as_f64().unwrap();
    // 800 MB of raw float32; statistics of 100,000 elements used to keep every value of each
    assert!(rss < 1024.0, "peak RSS {rss:.0} MiB");
    let st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(store.join("stats.json")).unwrap()).unwrap();
    let wide = &st["features"]["wide"];
    assert_eq!(wide["count"], 2000);
    let mean_t = (0..2000).map(|t| (t % 97) as f64).sum::<f64>() / 2000.0;
    for jx in [0usize, 54321, 99_999] {
        let want = mean_t + (jx as f32 * 0.001f32) as f64;
        let got = wide["mean"][jx].as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-3,
            "mean[{jx}] = {got}, expected {want}"
        );
        assert_eq!(
            wide["min"][jx].as_f64().unwrap(),
            (jx as f32 * 0.001f32) as f64
        );
    }
    assert_eq!(
        st["quantiles_exact"], false,
        "the wide feature's quantiles are sampled"
    );
    assert!(st["episodes"][0]["features"].get("wide").is_none());
    assert!(st["episodes"][0]["features"].get("action").is_some());
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
}

/// The zarr-python 3 venv (zarr v3 writers), made by scripts/setup.sh --dev.
fn zarr3(args: &[&std::ffi::OsStr]) -> Out {
    let p = repo().join(".cache/venv-zarr3/bin/python");
    assert!(
        p.exists(),
        "{} not found: scripts/setup.sh --dev (which scripts/test.sh runs) makes the zarr 3 venv",
        p.display()
    );
    run(std::process::Command::new(p)
        .arg(repo().join("tests/e2e/py/zarr3_buffer.py"))
        .args(args))
}

/// Diffusion Policy's real-robot layout: the replay buffer in a zarr 2 `ZipStore`
/// (`.zarr.zip`), read without unzipping; its JPEG 2000 image codec is named in the error.
#[test]
fn zip_stores_read_in_place_and_jpeg2000_is_named() {
    let d = tmp();
    let src = d.path().join("real.zarr.zip");
    make_buffer(&src, "zip");
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    check_buffer(&src, &store);
    let m = manifest(&store);
    assert_eq!(m["sources"][0]["format"], "zarr");
    assert_eq!(m["dataset_name"], "real");
    let j2k = d.path().join("j2k.zarr.zip");
    make_buffer(&j2k, "jpeg2k");
    let out = d.path().join("j2k-store");
    let o = ingest(&j2k, &out, &[]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("data/img/.zarray")
            && o.stderr.contains("imagecodecs_jpeg2k")
            && o.stderr.contains("JPEG 2000"),
        "{}",
        o.stderr
    );
    assert!(!out.exists());
}

/// zarr-python 3 writing its default format (v3: zarr.json, `c/` chunk keys, bytes + zstd /
/// blosc / gzip codecs, big endian, chunks split on two axes), as a directory and as a zip
/// store: every value equals zarr 3's own reading. Shards and checksum codecs are refused by
/// name.
#[test]
fn zarr_v3_stores_written_by_zarr_python_3_match_it() {
    let d = tmp();
    for (variant, name) in [("v3", "buf.zarr"), ("v3_zip", "buf.zarr.zip")] {
        let src = d.path().join(format!("{variant}-{name}"));
        let refs = d.path().join(format!("ref-{variant}"));
        let o = zarr3(&[
            "make".as_ref(),
            src.as_os_str(),
            refs.as_os_str(),
            variant.as_ref(),
        ]);
        assert_eq!(o.code, 0, "{}", o.stderr);
        let store = d.path().join(format!("store-{variant}"));
        ingest(&src, &store, &[]).ok();
        let o = py(
            "zarr_buffer.py",
            &["check_npy".as_ref(), refs.as_os_str(), store.as_os_str()],
        );
        assert!(
            o.code == 0 && o.stdout.starts_with("OK 3 episodes, 29 frames, 6 arrays"),
            "{variant}: {}\n{}",
            o.stdout,
            o.stderr
        );
        ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    }
    for (variant, want) in [("v3_sharded", "sharding_indexed"), ("v3_crc", "\"crc32c\"")] {
        let src = d.path().join(format!("{variant}.zarr"));
        let refs = d.path().join(format!("ref-{variant}"));
        let o = zarr3(&[
            "make".as_ref(),
            src.as_os_str(),
            refs.as_os_str(),
            variant.as_ref(),
        ]);
        assert_eq!(o.code, 0, "{}", o.stderr);
        let out = d.path().join(format!("store-{variant}"));
        let o = ingest(&src, &out, &[]);
        assert_eq!(o.code, 2, "{}", o.stderr);
        assert!(
            o.stderr.contains(want) && o.stderr.contains("zarr.json"),
            "{}",
            o.stderr
        );
        assert!(!out.exists());
    }
}
