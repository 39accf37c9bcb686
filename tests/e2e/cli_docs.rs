//! `ptpdata completions` and `ptpdata man`: generated from the same clap description as `--help`,
//! so every subcommand and enum value is in them.

use crate::util::{ptpdata, tmp};

const SUBCOMMANDS: [&str; 8] = [
    "ingest",
    "collect",
    "eval",
    "experiment",
    "cache",
    "train",
    "predict",
    "bench",
];

#[test]
fn completion_scripts_name_every_subcommand() {
    for shell in ["bash", "zsh", "fish", "elvish", "powershell"] {
        let o = ptpdata(&["completions", shell]).ok();
        for s in SUBCOMMANDS {
            assert!(o.stdout.contains(s), "{shell} completion lacks {s}");
        }
    }
    // bash's script is valid bash
    let d = tmp();
    let f = d.path().join("ptpdata.bash");
    std::fs::write(&f, ptpdata(&["completions", "bash"]).ok().stdout).unwrap();
    let st = std::process::Command::new("bash")
        .arg("-n")
        .arg(&f)
        .status()
        .unwrap();
    assert!(st.success(), "bash -n rejected the completion script");
    let o = ptpdata(&["completions", "tcsh"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("possible values: bash"), "{}", o.stderr);
}

#[test]
fn man_pages_cover_the_subcommands() {
    let top = ptpdata(&["man"]).ok().stdout;
    assert!(top.contains(".TH ptpdata 1"), "{top}");
    let d = tmp();
    let dir = d.path().join("man");
    ptpdata(&["man".as_ref(), "--out".as_ref(), dir.as_os_str()]).ok();
    for s in SUBCOMMANDS {
        assert!(
            dir.join(format!("ptpdata-{s}.1")).is_file(),
            "no page for {s}"
        );
    }
    let page = std::fs::read_to_string(dir.join("ptpdata-train-decoder.1")).unwrap();
    assert!(
        page.contains(".TH ptpdata\\-train\\-decoder 1")
            || page.contains(".TH ptpdata-train-decoder 1")
    );
    assert!(
        page.contains("obs\\-norm"),
        "the decoder page lists its options"
    );
}

/// `--help` lists the values of the options whose types live in the libraries (parsed by their
/// `FromStr`, advertised through `choices`), and the top-level help names every input format.
#[test]
fn help_lists_enum_values_and_input_formats() {
    let cases: [(&[&str], &[&str]); 5] = [
        (
            &["train", "decoder", "--help"],
            &[
                // --ptp also takes a number: its value name says so, not a closed list
                "--ptp <none|full|K>",
                "or a number K",
                "[possible values: dp, minmax]",
            ],
        ),
        (
            &["train", "encoder", "--help"],
            &["[possible values: resnet18, small-cnn]"],
        ),
        (
            &["eval", "--help"],
            &[
                "[possible values: ddpm, ddim]",
                "[possible values: fixed, random]",
                "[possible values: per-waypoint, per-step]",
            ],
        ),
        (&["cache", "--help"], &["[possible values: f32, f16]"]),
        (
            &["--help"],
            &["robomimic", "LeRobot v2.1", "MCAP", "zarr", "-v (info)"],
        ),
    ];
    for (args, wants) in cases {
        let o = ptpdata(args).ok();
        for w in wants {
            assert!(
                o.stdout.contains(w),
                "ptpdata {args:?} lacks {w:?}:\n{}",
                o.stdout
            );
        }
    }
    // The library's parser still decides: its aliases and --ptp K are accepted, its message
    // names what is expected.
    let o = ptpdata(&[
        "train", "decoder", "x", "--out", "y", "--cache", "z", "--ptp", "3x",
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("none, full or a number of past tokens"),
        "{}",
        o.stderr
    );
    let o = ptpdata(&[
        "train", "decoder", "x", "--out", "y", "--cache", "z", "--ptp", "4",
    ]);
    assert!(o.stderr.contains("not a ptpdata store"), "{}", o.stderr);
}

/// `-v`/`-vv` log the ingest's plan, per-part pipeline balance and per-episode timings through
/// `tracing`; RUST_LOG picks levels per crate; without either, nothing but warnings.
#[test]
fn verbose_flags_and_rust_log_turn_on_ingest_logging() {
    let d = tmp();
    let src = crate::util::testdata("robosuite/lift-1.4.1.hdf5");
    let run = |out: &str, extra: &[&str], rust_log: Option<&str>| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"));
        c.arg("ingest")
            .arg(&src)
            .arg("--out")
            .arg(d.path().join(out))
            .args(extra)
            .env_remove("RUST_LOG");
        if let Some(v) = rust_log {
            c.env("RUST_LOG", v);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let quiet = run("a", &[], None);
    assert!(
        !quiet.contains("INFO") && !quiet.contains("DEBUG"),
        "{quiet}"
    );
    let v = run("b", &["-v"], None);
    assert!(
        v.contains("source opened") && v.contains("part encoded"),
        "{v}"
    );
    assert!(
        v.contains("encoder_waited_for_reader_ms") && !v.contains("episode read"),
        "{v}"
    );
    let vv = run("c", &["-vv"], None);
    assert!(
        vv.contains("episode read") && vv.contains("episode written"),
        "{vv}"
    );
    let env = run("d", &[], Some("ptpdata_ingest=debug"));
    assert!(env.contains("episode read"), "{env}");
}
