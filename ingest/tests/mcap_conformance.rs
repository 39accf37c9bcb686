//! The MCAP conformance suite (foxglove/mcap `tests/conformance/data`, in
//! `../shared/testdata/mcap/conformance/`): every `X.mcap` read back as the record stream in
//! `X.json` beside it; plus the `mcap` crate's own test files, including a corrupt one.
#![cfg(feature = "mcap")]

use std::path::{Path, PathBuf};

use ptpdata_ingest::mcap_read::{info, info_from_summary, info_scan, record_stream, McapFile};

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

/// `mcap info` from the summary section gives what a scan of every record gives, on every file
/// of the conformance suite, the crate's files and the real bags that have a usable summary; and
/// the files without one are scanned.
#[test]
fn info_from_the_summary_equals_the_scan() {
    let mut files = Vec::new();
    mcaps(&testdata("mcap"), &mut files);
    files.sort();
    let (mut from_summary, mut scanned) = (0, 0);
    for f in &files {
        let m = McapFile::open(f).unwrap();
        let Ok(mut scan) = info_scan(f, &mut m.records()) else {
            // A damaged file: its summary may or may not be readable; nothing to compare.
            continue;
        };
        match info_from_summary(f, m.bytes()) {
            Ok(Some(mut s)) => {
                assert_eq!(s.read_from, "summary");
                s.read_from = "scan";
                scan.read_from = "scan";
                let (a, b) = (
                    serde_json::to_value(&s).unwrap(),
                    serde_json::to_value(&scan).unwrap(),
                );
                assert_eq!(a, b, "{}", f.display());
                assert_eq!(info(f).unwrap().read_from, "summary");
                from_summary += 1;
            }
            Ok(None) => {
                assert_eq!(info(f).unwrap().read_from, "scan", "{}", f.display());
                scanned += 1;
            }
            Err(e) => panic!("{}: a readable file's summary fails: {e}", f.display()),
        }
    }
    // The suite varies every option (-sum: a summary, -st: statistics, -chx: chunk indexes,
    // -mx: message indexes); both paths are exercised many times.
    assert!(
        from_summary >= 30 && scanned >= 300,
        "{from_summary} from summaries, {scanned} scanned"
    );
    let bag = info(&testdata("mcap/rosbag2/talker/talker.mcap")).unwrap();
    eprintln!(
        "{from_summary} from summaries, {scanned} scanned; talker.mcap: {}",
        bag.read_from
    );
}

/// The fuzzer's find: a ChunkIndex whose message-index-offsets map is not a whole number of
/// 10-byte entries made the `mcap` crate read its later fields from the wrong place and reserve
/// a 1.2 GB string. `check_record` now refuses it before that parser sees it.
#[test]
fn a_misaligned_index_map_is_refused_before_the_parser_allocates() {
    let f = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/regressions/mcap/chunk-index-misaligned-map");
    let bytes = std::fs::read(&f).unwrap();
    let e = info_from_summary(&f, &bytes).unwrap_err();
    assert!(
        e.to_string()
            .contains("not a whole number of 10-byte entries"),
        "{e}"
    );
    // The scan stops earlier, at the damaged Header record; an error either way, no allocation.
    assert!(record_stream(&f, &bytes).is_err());
    assert!(info(&f).is_err());
}
