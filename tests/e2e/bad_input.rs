//! Every bad input fails with exit code 2, a message naming the file, the HDF5 object and what
//! was expected, and leaves nothing on disk.

use std::path::{Path, PathBuf};

use crate::util::*;

/// Ingests `src` into `dir/out`, asserts the clean failure, returns stderr.
fn fails(dir: &Path, src: &Path, extra: &[&str], needles: &[&str]) -> String {
    let out: PathBuf = dir.join("out");
    let mut args: Vec<std::ffi::OsString> = vec![
        "ingest".into(),
        src.into(),
        "--out".into(),
        out.clone().into(),
        "-q".into(),
    ];
    args.extend(extra.iter().map(|s| s.into()));
    let o = ptpdata(&args);
    assert_eq!(
        o.code, 2,
        "expected exit 2\nstdout:{}\nstderr:{}",
        o.stdout, o.stderr
    );
    assert!(
        o.stderr.contains(&src.display().to_string()),
        "message names the file: {}",
        o.stderr
    );
    for n in needles {
        assert!(
            o.stderr.contains(n),
            "message should contain {n:?}: {}",
            o.stderr
        );
    }
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
    assert!(!out.exists(), "nothing may be written on failure");
    assert!(
        temp_leftovers(dir).is_empty(),
        "temporary store left behind: {:?}",
        temp_leftovers(dir)
    );
    o.stderr
}

#[test]
fn not_an_hdf5_file() {
    let d = tmp();
    let src = d.path().join("notes.hdf5");
    std::fs::write(&src, b"this is a text file, not HDF5\n").unwrap();
    fails(d.path(), &src, &[], &["no source can read"]);
    fails(
        d.path(),
        &src,
        &["--format", "robomimic"],
        &["not an HDF5 file"],
    );
}

#[test]
fn truncated_hdf5() {
    let d = tmp();
    let good = fixture(d.path(), "good");
    let bytes = std::fs::read(&good).unwrap();
    let src = d.path().join("truncated.hdf5");
    std::fs::write(&src, &bytes[..bytes.len() / 3]).unwrap();
    fails(d.path(), &src, &[], &["truncated"]);
}

#[test]
fn no_data_group() {
    let d = tmp();
    let src = fixture(d.path(), "no_data");
    fails(
        d.path(),
        &src,
        &[],
        &["/data", "expected a group `data`", "demos"],
    );
}

#[test]
fn obs_length_differs_from_actions() {
    let d = tmp();
    let src = fixture(d.path(), "len_mismatch");
    fails(
        d.path(),
        &src,
        &[],
        &[
            "/data/demo_10/obs/robot0_eef_pos",
            "rows like /data/demo_10/actions",
        ],
    );
}

#[test]
fn nan_in_actions_refused_unless_allowed() {
    let d = tmp();
    let src = fixture(d.path(), "nan_actions");
    fails(
        d.path(),
        &src,
        &[],
        &[
            "/data/demo_10/actions",
            "NaN or Inf at frame 3",
            "--allow-nonfinite",
        ],
    );
    let out = d.path().join("allowed");
    ingest(&src, &out, &["--allow-nonfinite"]).ok();
    let v = ptpdata(&["validate".as_ref(), out.as_os_str()]).ok();
    assert!(
        v.stderr.contains("warning") && v.stderr.contains("NaN"),
        "{}",
        v.stderr
    );
}

#[test]
fn empty_demo() {
    let d = tmp();
    let src = fixture(d.path(), "empty_demo");
    fails(d.path(), &src, &[], &["/data/demo_2", "empty demo"]);
}

#[test]
fn float_image() {
    let d = tmp();
    let src = fixture(d.path(), "float_image");
    fails(
        d.path(),
        &src,
        &[],
        &["/data/demo_0/obs/agentview_image", "uint8", "float32"],
    );
}

#[test]
fn wrongly_ranked_image() {
    let d = tmp();
    let src = fixture(d.path(), "rank3_image");
    fails(
        d.path(),
        &src,
        &[],
        &[
            "/data/demo_0/obs/agentview_image",
            "(N, H, W, C)",
            "[5, 32, 96]",
        ],
    );
    let src = fixture(d.path(), "chw_image");
    fails(
        d.path(),
        &src,
        &[],
        &["/data/demo_0/obs/agentview_image", "channels last"],
    );
}

#[test]
fn unknown_filter_key_lists_the_existing_ones() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    fails(
        d.path(),
        &src,
        &["--filter-key", "test"],
        &["\"test\"", "\"odd\", \"train\", \"valid\""],
    );
}

#[test]
fn unknown_obs_key_lists_the_existing_ones() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    fails(
        d.path(),
        &src,
        &["--obs-keys", "wrist_image"],
        &["wrist_image", "agentview_image"],
    );
}

#[test]
fn non_utf8_text_is_stored_escaped_and_every_reader_opens_the_store() {
    let d = tmp();
    let src = fixture(d.path(), "odd_text");
    let store = d.path().join("s");
    let o = ingest(&src, &store, &["--json"]).ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let w = j["warnings"].to_string();
    for needle in [
        "/data/@env_name: text is not valid UTF-8",
        "/data/demo_0/@model_file: text is not valid UTF-8",
        "/data/@env_args: expected a JSON object",
        "num_samples is 999",
        "/mask/stale: names 1 demo(s) not under /data",
    ] {
        assert!(w.contains(needle), "{needle}: {w}");
    }
    for cmd in ["info", "validate", "stats"] {
        ptpdata(&[cmd.as_ref(), store.as_os_str()]).ok();
    }
    // the escaped text, losslessly, where pyarrow and json read it
    let m = manifest(&store);
    assert_eq!(m["env"]["env_name"], "Lift\\xff\\xfe-\\\\v2");
    let o = py("read_store.py", &[store.as_os_str()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
    assert!(o.stdout.contains(r"<xml>\\xc3("), "{}", o.stdout);
}

#[test]
fn duplicate_demo_numbers_are_refused() {
    let d = tmp();
    let src = fixture(d.path(), "dup_demo");
    fails(
        d.path(),
        &src,
        &[],
        &["demo_010", "demo_10", "both demo 10"],
    );
}

#[test]
fn inputs_that_are_missing_empty_or_oddly_named_say_so() {
    let d = tmp();
    let out = d.path().join("s");
    let missing = d.path().join("nope.hdf5");
    let o = ingest(&missing, &out, &[]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("nope.hdf5") && o.stderr.contains("does not exist"),
        "{}",
        o.stderr
    );
    let empty = d.path().join("empty.hdf5");
    std::fs::write(&empty, b"").unwrap();
    let o = ingest(&empty, &out, &[]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("empty file (0 bytes)"), "{}", o.stderr);
    use std::os::unix::ffi::OsStrExt;
    let odd = d.path().join(std::ffi::OsStr::from_bytes(b"caf\xe9.hdf5"));
    std::fs::copy(testdata("robosuite/lift-1.4.1.hdf5"), &odd).unwrap();
    let o = ingest(&odd, &out, &[]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("valid UTF-8") && !o.stderr.contains("truncated"),
        "{}",
        o.stderr
    );
    // a damaged MCAP names the file and the damage, not "expected not a readable …"
    let f = d.path().join("r.mcap");
    py("make_mcap.py", &[f.as_os_str()]).ok();
    let b = std::fs::read(&f).unwrap();
    std::fs::write(&f, &b[..b.len() / 2]).unwrap();
    let m = d.path().join("m.toml");
    std::fs::write(
        &m,
        "fps = 10\n[[features]]\nname = \"a\"\ntopic = \"/cmd\"\nfield = \"data\"\n",
    )
    .unwrap();
    let o = ingest(&f, &out, &["--mapping", m.to_str().unwrap()]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("r.mcap") && !o.stderr.contains("expected not"),
        "{}",
        o.stderr
    );
    assert!(!out.exists());
}

/// A LeRobot user's Hub id is not downloaded: the message says so and how to fetch it, once.
#[test]
fn a_hub_id_is_not_downloaded_and_the_message_says_how_to_fetch_it() {
    let d = tmp();
    let o = run(std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .current_dir(d.path())
        .args(["ingest", "lerobot/pusht", "--out", "pusht", "-q"]));
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("looks like a Hugging Face Hub id")
            && o.stderr
                .contains("huggingface-cli download lerobot/pusht --repo-type dataset"),
        "{}",
        o.stderr
    );
    assert_eq!(
        o.stderr.matches("does not exist").count(),
        1,
        "{}",
        o.stderr
    );
    assert!(!d.path().join("pusht").exists());
    // an ordinary missing path gets no such hint
    let o = ptpdata(&[
        "ingest",
        "/nonexistent/demo.hdf5",
        "--out",
        "/tmp/never",
        "-q",
    ]);
    assert!(
        o.stderr.contains("the input does not exist") && !o.stderr.contains("Hub"),
        "{}",
        o.stderr
    );
}
