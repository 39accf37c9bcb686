//! `ptpdata ingest --format mcap --mapping …`: recordings written by the reference Python writers
//! (ROS 2 CDR, JSON, protobuf), aligned as-of and checked frame by frame — and the sync report —
//! against an independent alignment in Python; rosbag2's real bags; bad inputs.

use std::path::{Path, PathBuf};

use crate::util::*;

fn recording(dir: &Path, variant: &str) -> PathBuf {
    let p = dir.join(format!("{variant}.mcap"));
    py(
        "mcap_robot.py",
        &["make".as_ref(), p.as_os_str(), variant.as_ref()],
    )
    .ok();
    p
}

fn check(src: &Path, mapping: &Path, store: &Path) -> String {
    oracle(
        "mcap_robot.py",
        &[
            "check".as_ref(),
            src.as_os_str(),
            mapping.as_os_str(),
            store.as_os_str(),
        ],
        store,
    )
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

const ROS2_MAPPING: &str = r#"{"fps": 10, "max_age": 0.15, "episodes": {"split": "gap", "gap": 1.0},
 "features": [
  {"name": "observation.state", "topic": "/joint_states", "field": "position"},
  {"name": "action", "topic": "/cmd", "field": "data"},
  {"name": "observation.images.png", "topic": "/camera/png"},
  {"name": "observation.images.jpeg", "topic": "/camera/jpeg"},
  {"name": "observation.images.raw", "topic": "/camera/raw"}]}"#;

#[test]
fn ros2_recording_aligned_as_of_matches_the_oracle() {
    let d = tmp();
    let src = recording(d.path(), "ros2");
    let mapping = write(d.path(), "map.json", ROS2_MAPPING);
    let store = d.path().join("store");
    let o = ingest(&src, &store, &["--mapping", mapping.to_str().unwrap()]).ok();
    assert!(
        o.stderr.contains("sync:") && o.stderr.contains("p95 ms"),
        "{}",
        o.stderr
    );
    let out = check(&src, &mapping, &store);
    assert!(
        out.contains("2 episodes, 50 frames, 6 stale ticks"),
        "{out}"
    );
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let m = manifest(&store);
    assert_eq!(m["fps"], 10.0);
    assert_eq!(m["sources"][0]["format"], "mcap");
    assert_eq!(
        m["env"]["mcap"]["sync_report"]["features"]["action"]["stale_ticks"],
        4
    );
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
    assert!(kinds.contains(&("observation.images.raw".into(), "image".into())));

    // The same mapping in TOML, on header stamps (the command topic has none: log time for it),
    // split on the /episode marker topic, with --json output.
    let toml = write(
        d.path(),
        "map.toml",
        r#"
fps = 10
max_age = 0.15
time = "header"
[episodes]
split = "topic"
topic = "/episode"
[[features]]
name = "observation.state"
topic = "/joint_states"
field = "position"
[[features]]
name = "action"
topic = "/cmd"
field = "data"
time = "log"
[[features]]
name = "observation.images.png"
topic = "/camera/png"
"#,
    );
    let as_json = write(
        d.path(),
        "map2.json",
        r#"{"fps": 10, "max_age": 0.15, "time": "header",
        "episodes": {"split": "topic", "topic": "/episode"},
        "features": [{"name": "observation.state", "topic": "/joint_states", "field": "position"},
                     {"name": "action", "topic": "/cmd", "field": "data", "time": "log"},
                     {"name": "observation.images.png", "topic": "/camera/png"}]}"#,
    );
    let store2 = d.path().join("store2");
    let o = ingest(
        &src,
        &store2,
        &[
            "--format",
            "mcap",
            "--mapping",
            toml.to_str().unwrap(),
            "--json",
        ],
    )
    .ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(j["sync_report"]["time"], "header");
    check(&src, &as_json, &store2);
}

#[test]
fn json_and_protobuf_recordings_match_the_oracle() {
    let d = tmp();
    let src = recording(d.path(), "json");
    let mapping = write(
        d.path(),
        "json.json",
        r#"{"fps": 20, "episodes": {"split": "gap", "gap": 1.0},
        "features": [{"name": "observation.state", "topic": "/joint_states", "field": "position"},
                     {"name": "action", "topic": "/cmd", "field": "data"},
                     {"name": "observation.images.png", "topic": "/camera/png"},
                     {"name": "observation.images.jpeg", "topic": "/camera/jpeg"}]}"#,
    );
    let store = d.path().join("json.store");
    ingest(&src, &store, &["--mapping", mapping.to_str().unwrap()]).ok();
    assert!(check(&src, &mapping, &store).contains("2 episodes, 99 frames"));

    // foxglove protobuf schemas (FileDescriptorSet), header (timestamp) clock, nested field paths.
    let src = recording(d.path(), "protobuf");
    let mapping = write(
        d.path(),
        "pb.json",
        r#"{"fps": 10, "max_age": 0.15, "time": "header",
        "episodes": {"split": "topic", "topic": "/episode"},
        "features": [{"name": "observation.state", "topic": "/joint_states",
                      "fields": ["pose.position.x", "pose.position.y", "pose.position.z", "pose.orientation.w"]},
                     {"name": "action", "topic": "/cmd", "fields": ["x", "y", "z"], "time": "log"},
                     {"name": "observation.images.png", "topic": "/camera/png"},
                     {"name": "observation.images.jpeg", "topic": "/camera/jpeg"}]}"#,
    );
    let store = d.path().join("pb.store");
    ingest(&src, &store, &["--mapping", mapping.to_str().unwrap()]).ok();
    assert!(check(&src, &mapping, &store).contains("2 episodes, 50 frames"));
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
}

#[test]
fn rosbag2_bag_directory_ingests() {
    let d = tmp();
    // rosbag2's real cdr_test bag (a directory with metadata.yaml and one .mcap).
    let bag = testdata("mcap/rosbag2/cdr_test");
    let mapping = write(d.path(), "m.toml", "fps = 20\nmax_age = 0.2\n[[features]]\nname = \"observation.basic\"\ntopic = \"/test_topic\"\nfields = [\"int32_value\", \"float64_value\", \"bool_value\"]\n[[features]]\nname = \"observation.arrays\"\ntopic = \"/array_topic\"\nfield = \"float64_values\"\ndtype = \"float64\"\n");
    let store = d.path().join("s");
    ingest(&bag, &store, &["--mapping", mapping.to_str().unwrap()]).ok();
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let m = manifest(&store);
    assert_eq!(m["num_episodes"], 1);
    let f = &m["features"].as_array().unwrap();
    assert_eq!(f[0]["shape"], serde_json::json!([3]));
    assert_eq!(f[1]["dtype"], "float64");
    assert_eq!(f[1]["shape"], serde_json::json!([3]));
    // int32_value is 123 in every BasicTypes message of the bag
    let o = ptpdata(&["stats".as_ref(), store.as_os_str(), "--json".as_ref()]).ok();
    let s: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let basic = &s["features"]["observation.basic"];
    assert_eq!(basic["min"][0], 123.0, "{basic}");
    assert_eq!(basic["max"][0], 123.0, "{basic}");
}

#[test]
fn bad_mcap_inputs_fail_clearly_and_write_nothing() {
    let d = tmp();
    let good = recording(d.path(), "ros2");
    let mapping = write(d.path(), "map.json", ROS2_MAPPING);
    let m = mapping.to_str().unwrap();
    let wrong_topic = write(
        d.path(),
        "t.toml",
        "fps = 10\n[[features]]\nname = \"a\"\ntopic = \"/nope\"\nfield = \"data\"\n",
    );
    let bad_field = write(
        d.path(),
        "f.toml",
        "fps = 10\n[[features]]\nname = \"a\"\ntopic = \"/cmd\"\nfield = \"layout.nothing\"\n",
    );
    let basic = write(
        d.path(),
        "basic.toml",
        "fps = 10\n[[features]]\nname = \"a\"\ntopic = \"/test_topic\"\nfield = \"int32_value\"\n",
    );
    let bad_toml = write(d.path(), "b.toml", "fps = 10\nfeatures = 3\n");
    let cases: Vec<(PathBuf, Vec<&str>, &str)> = vec![
        (good.clone(), vec![], "a mapping file (--mapping FILE)"),
        (
            testdata("mcap/crate/chunk_not_closed.mcap"),
            vec!["--format", "mcap", "--mapping", m],
            "chunk_not_closed.mcap",
        ),
        (
            testdata("mcap/rosbag2/wrong_rmw_test/wrong_rmw_test_0.mcap"),
            vec!["--mapping", basic.to_str().unwrap()],
            "topic /test_topic: message encoding \"wrong_format\"",
        ),
        (
            good.clone(),
            vec!["--mapping", wrong_topic.to_str().unwrap()],
            "topic /nope: expected messages for feature \"a\"; the file's topics are",
        ),
        (
            good.clone(),
            vec!["--mapping", bad_field.to_str().unwrap()],
            "no field \"layout.nothing\"",
        ),
        (
            good.clone(),
            vec!["--mapping", bad_toml.to_str().unwrap()],
            "b.toml: mapping: expected a valid mapping",
        ),
    ];
    for (src, args, want) in cases {
        let store = d.path().join("out");
        let o = ingest(&src, &store, &args);
        assert_eq!(o.code, 2, "{}: {args:?}: {}", src.display(), o.stderr);
        assert!(
            o.stderr.contains(want),
            "{}: wanted {want:?} in\n{}",
            src.display(),
            o.stderr
        );
        assert!(!store.exists());
        assert!(temp_leftovers(d.path()).is_empty());
    }
}
