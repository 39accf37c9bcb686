//! The MCAP conformance suite (foxglove/mcap `tests/conformance/data`, in
//! `../shared/testdata/mcap/conformance/`): every `X.mcap` read back as the record stream in
//! `X.json` beside it; plus the `mcap` crate's own test files, including a corrupt one.
#![cfg(feature = "mcap")]

use std::path::{Path, PathBuf};

use ptpdata_ingest::mcap_read::{info, record_stream};

fn testdata(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/testdata")
        .join(rel);
    assert!(
        p.exists(),
        "{} is missing: the shared test data must sit beside the checkout",
        p.display()
    );
    p
}

fn mcaps(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            mcaps(&p, out);
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
}

#[test]
fn every_conformance_file_gives_its_expected_record_stream() {
    let mut files = Vec::new();
    mcaps(&testdata("mcap/conformance"), &mut files);
    files.sort();
    assert_eq!(files.len(), 416, "the suite has 416 inputs");
    let mut failures = Vec::new();
    for f in &files {
        let expected: serde_json::Value =
            serde_json::from_slice(&std::fs::read(f.with_extension("json")).unwrap()).unwrap();
        let bytes = std::fs::read(f).unwrap();
        match record_stream(f, &bytes) {
            Ok(got) => {
                if serde_json::Value::Array(got.clone()) != expected["records"] {
                    let n = got
                        .iter()
                        .zip(expected["records"].as_array().unwrap())
                        .position(|(a, b)| a != b)
                        .unwrap_or(got.len());
                    failures.push(format!(
                        "{}: record {n}: got {} expected {}",
                        f.display(),
                        got.get(n)
                            .map(|v| v.to_string())
                            .unwrap_or("nothing".into()),
                        expected["records"]
                            .get(n)
                            .map(|v| v.to_string())
                            .unwrap_or("nothing".into())
                    ));
                }
            }
            Err(e) => failures.push(format!("{}: {e}", f.display())),
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} differ:\n{}",
        failures.len(),
        files.len(),
        failures[..failures.len().min(5)].join("\n")
    );
}

#[test]
fn crate_files_and_real_bags_summarise_and_damage_is_an_error() {
    let u = info(&testdata("mcap/crate/uncompressed.mcap")).unwrap();
    let c = info(&testdata("mcap/crate/compressed.mcap")).unwrap();
    assert_eq!(u.messages, 826);
    assert_eq!(c.messages, 826);
    assert_eq!(c.compressions, vec!["zstd".to_string()]);
    assert_eq!(
        u.channels
            .iter()
            .map(|c| (c.topic.clone(), c.messages))
            .collect::<Vec<_>>(),
        c.channels
            .iter()
            .map(|c| (c.topic.clone(), c.messages))
            .collect::<Vec<_>>()
    );
    let streamed = info(&testdata("mcap/crate/zstd_chunk_with_padding.mcap")).unwrap();
    assert!(streamed.messages > 0, "no summary section: read linearly");

    let bag = info(&testdata("mcap/rosbag2/talker/talker.mcap")).unwrap();
    assert_eq!(bag.profile, "ros2");
    assert!(bag
        .channels
        .iter()
        .any(|c| c.schema.as_deref() == Some("std_msgs/msg/String")
            && c.message_encoding == "cdr"
            && c.schema_encoding.as_deref() == Some("ros2msg")));
    let wrong = info(&testdata(
        "mcap/rosbag2/wrong_rmw_test/wrong_rmw_test_0.mcap",
    ))
    .unwrap();
    assert!(wrong
        .channels
        .iter()
        .any(|c| c.message_encoding == "wrong_format"));

    let bad = testdata("mcap/crate/chunk_not_closed.mcap");
    let e = info(&bad).unwrap_err();
    assert!(e.to_string().contains("chunk_not_closed.mcap"), "{e}");
    let e = record_stream(&bad, &std::fs::read(&bad).unwrap()).unwrap_err();
    assert!(e.to_string().contains("not a readable MCAP file"), "{e}");
}
