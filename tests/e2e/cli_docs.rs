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
