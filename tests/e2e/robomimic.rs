//! Ingest of robomimic files the code has never seen: h5py-written fixtures and robosuite's demos.

use crate::util::*;

#[test]
fn h5py_fixture_every_value_matches() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("store");
    ingest(&src, &store, &[]).ok();
    check_store(&src, &store, "{}");
    let m = manifest(&store);
    // numeric order despite h5py's alphabetical storage (demo_0, demo_10, demo_100, …)
    assert_eq!(m["num_episodes"], 5);
    assert_eq!(m["fps"], 20.0);
    assert_eq!(m["env"]["env_args"]["env_name"], "FixtureEnv");
    assert_eq!(m["splits"]["train"], 4);
    assert_eq!(m["splits"]["odd"], 1);
    let kinds: Vec<(String, String)> = m["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["name"].as_str().unwrap().to_string(),
                f["kind"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert!(kinds.contains(&("obs.agentview_image".into(), "image".into())));
    assert!(kinds.contains(&("actions".into(), "action".into())));
    assert!(kinds.contains(&("rewards".into(), "reward".into())));
    assert!(kinds.contains(&("obs.flag".into(), "state".into())));
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
}

#[test]
fn filter_key_next_obs_and_obs_keys() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let a = d.path().join("a");
    ingest(&src, &a, &["--filter-key", "train", "--next-obs"]).ok();
    check_store(&src, &a, r#"{"filter_key": "train", "next_obs": true}"#);
    let b = d.path().join("b");
    ingest(&src, &b, &["--obs-keys", "agentview_image,object"]).ok();
    check_store(&src, &b, r#"{"obs_keys": ["agentview_image", "object"]}"#);
    let names: Vec<String> = manifest(&b)["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        names,
        [
            "actions",
            "rewards",
            "dones",
            "states",
            "obs.agentview_image",
            "obs.object"
        ]
    );
}

#[test]
fn robosuite_raw_demo_files() {
    let d = tmp();
    for (file, episodes, first) in [
        ("lift-1.4.1.hdf5", 3, "demo_1"),
        ("nut-assembly-1.0.1.hdf5", 1, "demo_1"),
        ("stack-1.0.1.hdf5", 1, "demo_1"),
    ] {
        let src = testdata(&format!("robosuite/{file}"));
        let store = d.path().join(file);
        ingest(&src, &store, &[]).ok();
        check_store(&src, &store, "{}");
        let m = manifest(&store);
        assert_eq!(m["num_episodes"], episodes);
        assert!(
            m["env"]["env"].is_string(),
            "robosuite's data.attrs.env kept: {}",
            m["env"]
        );
        assert!(m["env"]["env_info"].is_object(), "env_info JSON parsed");
        let info = ptpdata(&["info".as_ref(), store.as_os_str(), "--json".as_ref()]).ok();
        let j: serde_json::Value = serde_json::from_str(&info.stdout).unwrap();
        assert_eq!(j["episodes"], episodes);
        assert!(info.stdout.contains(first) || j["sources"][0]["format"] == "robomimic");
    }
    // lift keeps the inline MJCF of each demo as per-episode metadata
    let out = d.path().join("lift-1.4.1.hdf5");
    let st = ptpdata(&["stats".as_ref(), out.as_os_str(), "--json".as_ref()]).ok();
    let s: serde_json::Value = serde_json::from_str(&st.stdout).unwrap();
    assert_eq!(s["features"]["actions"]["count"], 1384);
    assert_eq!(
        s["features"]["actions"]["mean"].as_array().unwrap().len(),
        7
    );
}

#[test]
fn many_parts_and_threads_give_the_same_store_contents() {
    let d = tmp();
    let demo_dir = d.path().join("demo");
    let o = ptpdata(&[
        "demo".as_ref(),
        "--out".as_ref(),
        demo_dir.as_os_str(),
        "--episodes".as_ref(),
        "6".as_ref(),
        "--no-train".as_ref(),
    ])
    .ok();
    assert!(
        o.stdout.contains("obs.agentview_image") && o.stdout.contains("episodes     6"),
        "{}",
        o.stdout
    );
    let src = demo_dir.join("demo.hdf5");
    // the generator's own output (parallel libdeflate + H5Dwrite_chunk) read back by h5py
    check_store(&src, &demo_dir.join("store"), "{}");
    let one = d.path().join("one");
    let many = d.path().join("many");
    ingest(&src, &one, &["--threads", "1"]).ok();
    ingest(&src, &many, &["--threads", "2", "--part-mib", "1"]).ok();
    check_store(&src, &many, "{}");
    let parts = std::fs::read_dir(many.join("frames")).unwrap().count();
    assert!(parts >= 3, "expected several parts, got {parts}");
    let (a, b) = (manifest(&one), manifest(&many));
    assert_eq!(a["num_frames"], b["num_frames"]);
    let sa = std::fs::read(one.join("stats.json")).unwrap();
    let sb = std::fs::read(many.join("stats.json")).unwrap();
    let (ja, jb): (serde_json::Value, serde_json::Value) = (
        serde_json::from_slice(&sa).unwrap(),
        serde_json::from_slice(&sb).unwrap(),
    );
    for f in ["actions", "obs.agentview_image"] {
        for k in ["count", "min", "max", "q50"] {
            assert_eq!(ja["features"][f][k], jb["features"][f][k], "{f} {k}");
        }
    }
}
