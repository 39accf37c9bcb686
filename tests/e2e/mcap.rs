//! `ptpdata mcap info|records` on the real MCAP files of ../shared/testdata.

use crate::util::*;

#[test]
fn mcap_info_and_records() {
    let bag = testdata("mcap/rosbag2/cdr_test/cdr_test_0.mcap");
    let o = ptpdata(&[
        "mcap".as_ref(),
        "info".as_ref(),
        bag.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(j["profile"], "ros2");
    let topics: Vec<&str> = j["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["schema"].as_str().unwrap_or(""))
        .collect();
    assert!(
        topics.contains(&"test_msgs/msg/Arrays") && topics.contains(&"test_msgs/msg/BasicTypes"),
        "{topics:?}"
    );
    let human = ptpdata(&["mcap".as_ref(), "info".as_ref(), bag.as_os_str()]).ok();
    assert!(
        human.stdout.contains("test_msgs/msg/BasicTypes (ros2msg)"),
        "{}",
        human.stdout
    );

    let conf = testdata("mcap/conformance/TenMessages/TenMessages-ch-chx-mx-st-sum.mcap");
    let o = ptpdata(&["mcap".as_ref(), "records".as_ref(), conf.as_os_str()]).ok();
    let got: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let want: serde_json::Value =
        serde_json::from_slice(&std::fs::read(conf.with_extension("json")).unwrap()).unwrap();
    assert_eq!(got["records"], want["records"]);

    let bad = testdata("mcap/crate/chunk_not_closed.mcap");
    let o = ptpdata(&["mcap".as_ref(), "info".as_ref(), bad.as_os_str()]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("chunk_not_closed.mcap: not a readable MCAP file"),
        "{}",
        o.stderr
    );
}

#[test]
fn mcap_cat_decodes_ros2_messages_written_by_the_reference_writer() {
    let d = tmp();
    let f = d.path().join("gen.mcap");
    py("make_mcap.py", &[f.as_os_str()]).ok();
    let o = ptpdata(&[
        "mcap".as_ref(),
        "cat".as_ref(),
        f.as_os_str(),
        "--topic".as_ref(),
        "/joint_states".as_ref(),
    ])
    .ok();
    let msgs: Vec<serde_json::Value> = o
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(msgs.len(), 50);
    for (i, m) in msgs.iter().enumerate() {
        let t = 1_000_000_000u64 + i as u64 * 20_000_000;
        assert_eq!(m["log_time"], t);
        let js = &m["message"];
        assert_eq!(js["header"]["stamp"]["sec"], t / 1_000_000_000);
        assert_eq!(js["header"]["stamp"]["nanosec"], t % 1_000_000_000);
        assert_eq!(js["header"]["frame_id"], "base");
        assert_eq!(js["name"], serde_json::json!(["j0", "j1", "j2"]));
        let pos: Vec<f64> = js["position"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // (serde_json's default float parsing may differ from the written value by an ulp)
        let want = [i as f64 * 0.1, -(i as f64) * 0.2, 0.5];
        assert!(
            pos.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{pos:?} vs {want:?}"
        );
        assert_eq!(js["velocity"], serde_json::json!([1.0, 2.0, 3.0]));
        assert_eq!(js["effort"], serde_json::json!([]));
    }
    // nested types, sequences of structs, and --limit
    let o = ptpdata(&[
        "mcap".as_ref(),
        "cat".as_ref(),
        f.as_os_str(),
        "--topic".as_ref(),
        "/pose".as_ref(),
        "--topic".as_ref(),
        "/cmd".as_ref(),
        "--limit".as_ref(),
        "4".as_ref(),
    ])
    .ok();
    let msgs: Vec<serde_json::Value> = o
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(msgs.len(), 4);
    let pose = msgs.iter().find(|m| m["topic"] == "/pose").unwrap();
    assert_eq!(pose["message"]["pose"]["orientation"]["w"], 1.0);
    assert_eq!(pose["message"]["header"]["frame_id"], "world");
    let cmd = msgs.iter().find(|m| m["topic"] == "/cmd").unwrap();
    assert_eq!(cmd["message"]["layout"]["dim"][0]["label"], "x");
    assert_eq!(cmd["message"]["data"], serde_json::json!([0.0, 0.5]));

    // a real rosbag2 bag with every CDR primitive and array kind decodes; the wrong-rmw one is
    // refused naming its topic and encoding
    let bag = testdata("mcap/rosbag2/cdr_test/cdr_test_0.mcap");
    let o = ptpdata(&["mcap".as_ref(), "cat".as_ref(), bag.as_os_str()]).ok();
    let n = o.stdout.lines().count();
    let info: serde_json::Value = serde_json::from_str(
        &ptpdata(&[
            "mcap".as_ref(),
            "info".as_ref(),
            bag.as_os_str(),
            "--json".as_ref(),
        ])
        .ok()
        .stdout,
    )
    .unwrap();
    assert_eq!(n as u64, info["messages"].as_u64().unwrap());
    assert!(
        o.stdout.contains("\"float64_value\""),
        "{}",
        &o.stdout[..o.stdout.len().min(500)]
    );
    // test_msgs/Arrays carries its schema defaults: every primitive array kind, nested structs
    // (including constants-only ones) and the alignment after them decode to exactly those
    let arrays: serde_json::Value = serde_json::from_str(
        o.stdout
            .lines()
            .find(|l| l.contains("\"/array_topic\""))
            .unwrap(),
    )
    .unwrap();
    let m = &arrays["message"];
    assert_eq!(
        m["int32_values_default"],
        serde_json::json!([0, 2147483647i64, -2147483648i64])
    );
    assert_eq!(
        m["uint64_values_default"],
        serde_json::json!([0u64, 1u64, u64::MAX])
    );
    assert_eq!(
        m["string_values_default"],
        serde_json::json!(["", "max value", "min value"])
    );
    assert_eq!(
        m["float32_values_default"],
        serde_json::json!([1.125, 0.0, -1.125])
    );
    assert_eq!(m["int8_values_default"], serde_json::json!([0, 127, -128]));
    let wrong = testdata("mcap/rosbag2/wrong_rmw_test/wrong_rmw_test_0.mcap");
    let o = ptpdata(&["mcap".as_ref(), "cat".as_ref(), wrong.as_os_str()]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("\"wrong_format\"") && o.stderr.contains("topic"),
        "{}",
        o.stderr
    );
}

#[test]
fn mcap_cat_decodes_json_channels() {
    let d = tmp();
    let f = d.path().join("json.mcap");
    py("make_mcap.py", &[f.as_os_str(), "json".as_ref()]).ok();
    let o = ptpdata(&["mcap".as_ref(), "cat".as_ref(), f.as_os_str()]).ok();
    let msgs: Vec<serde_json::Value> = o
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(msgs.len(), 20);
    for (i, m) in msgs.iter().enumerate() {
        assert_eq!(m["topic"], "/gripper");
        assert_eq!(m["message"]["width"], i as f64 * 0.25);
        assert_eq!(m["message"]["closed"], i % 2 == 0);
        assert_eq!(m["message"]["id"], i);
    }
}

/// Offsets of the records of an MCAP file: (opcode, offset of the record's body, body length).
fn records_of(b: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= b.len() {
        let op = b[at];
        let len = u64::from_le_bytes(b[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((op, at + 9, len));
        if op == 0x02 {
            break; // footer
        }
        at += 9 + len;
    }
    out
}

#[test]
fn hostile_sizes_and_byte_mutations_never_crash_the_mcap_readers() {
    let d = tmp();
    let f = d.path().join("ros2.mcap");
    py("make_mcap.py", &[f.as_os_str()]).ok();
    let good = std::fs::read(&f).unwrap();
    let recs = records_of(&good);
    let (_, chunk, _) = *recs
        .iter()
        .find(|r| r.0 == 0x06)
        .expect("the reference writer chunks");
    // start, end time, uncompressed size, crc, compression (u32 length + name), records
    assert_eq!(
        &good[chunk + 28..chunk + 36],
        b"\x04\0\0\0zstd",
        "a zstd chunk"
    );
    let mapping = d.path().join("m.toml");
    std::fs::write(
        &mapping,
        "fps = 10\n[[features]]\nname = \"action\"\ntopic = \"/cmd\"\nfield = \"data\"\n",
    )
    .unwrap();
    let run_all = |bad: &std::path::Path, what: &str, with_ingest: bool| {
        for args in [
            vec!["mcap", "info"],
            vec!["mcap", "records"],
            vec!["mcap", "cat"],
        ] {
            let mut a: Vec<&std::ffi::OsStr> = args.iter().map(|s| s.as_ref()).collect();
            a.push(bad.as_os_str());
            let o = ptpdata(&a);
            assert!(
                o.code == 0 || o.code == 2,
                "{what}: ptpdata {args:?} exited {}: {}",
                o.code,
                o.stderr
            );
            if o.code == 2 {
                assert!(o.stderr.contains(&*bad.to_string_lossy()), "{}", o.stderr);
            }
        }
        if !with_ingest {
            return;
        }
        let out = d.path().join("store");
        let o = ingest(bad, &out, &["--mapping", mapping.to_str().unwrap()]);
        assert!(
            o.code == 0 || o.code == 2,
            "{what}: ingest exited {}: {}",
            o.code,
            o.stderr
        );
        let _ = std::fs::remove_dir_all(&out);
    };
    // the chunk's uncompressed size (after two u64 times) set to 2^60: refused, naming the size
    let bad = d.path().join("huge.mcap");
    let mut b = good.clone();
    b[chunk + 16..chunk + 24].copy_from_slice(&(1u64 << 60).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    // `mcap info` reads the summary section, which the damage does not touch; the readers that
    // unpack chunks refuse it.
    let o = ptpdata(&["mcap".as_ref(), "info".as_ref(), bad.as_os_str()]).ok();
    assert!(
        o.stdout.contains("read from the summary section"),
        "{}",
        o.stdout
    );
    let o = ptpdata(&["mcap".as_ref(), "records".as_ref(), bad.as_os_str()]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("1152921504606846976 bytes uncompressed"),
        "{}",
        o.stderr
    );
    run_all(&bad, "uncompressed size 2^60", true);
    // every record length and the chunk's inner sizes set to huge values, one at a time
    let mut fields: Vec<usize> = recs.iter().map(|r| r.1 - 8).collect();
    fields.extend([chunk + 16, chunk + 36]); // uncompressed size, records length
    for (k, at) in fields.into_iter().enumerate() {
        for v in [u64::MAX, (good.len() as u64) * 1000] {
            let mut b = good.clone();
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            std::fs::write(&bad, &b).unwrap();
            run_all(&bad, &format!("field {k} at {at} = {v}"), false);
        }
    }
    // random byte mutations (deterministic)
    let mut x = 0x2545F4914F6CDD1Du64;
    for i in 0..20 {
        let mut b = good.clone();
        for _ in 0..1 + i % 4 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let at = (x as usize) % b.len();
            b[at] = (x >> 32) as u8;
        }
        std::fs::write(&bad, &b).unwrap();
        run_all(&bad, &format!("mutation {i}"), i % 4 == 0);
    }
}

/// Output piped into a reader that has stopped (`| head -1`) ends the command quietly: no panic
/// message, death by SIGPIPE as `cat` has. Before, `println!` panicked on the closed pipe.
#[test]
fn a_closed_stdout_pipe_is_not_a_panic() {
    use std::io::Read;
    use std::os::unix::process::ExitStatusExt;
    let bag = testdata("mcap/rosbag2/talker/talker.mcap");
    for args in [
        vec!["mcap".as_ref(), "info".as_ref(), bag.as_os_str()],
        vec!["mcap".as_ref(), "cat".as_ref(), bag.as_os_str()],
        vec!["--help".as_ref()],
    ] {
        // The reading end is closed before the command writes anything.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
            .args(&args)
            .stdout(writer)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut err = String::new();
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        let status = child.wait().unwrap();
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_eq!(
            status.signal(),
            Some(libc::SIGPIPE),
            "{args:?}: {status:?} {err}"
        );
    }
}
