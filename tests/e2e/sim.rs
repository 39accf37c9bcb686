//! `ptpdata collect` and `ptpdata eval` in MuJoCo (aloha-return).

use crate::util::*;

#[test]
fn collect_validate_and_evaluate_aloha_return() {
    let d = tmp();
    let store = d.path().join("aloha");
    let o = ptpdata(&[
        "collect".as_ref(),
        "aloha-return".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--cameras".as_ref(),
        "top".as_ref(),
        "--out".as_ref(),
        store.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let rep: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(rep["episodes_written"], 2);
    assert_eq!(rep["successes"], 2, "{rep}");
    assert!(rep["memory"]["chance"].as_f64().is_some());
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let m = manifest(&store);
    assert_eq!(m["num_frames"], 1000);
    assert_eq!(m["fps"], 50.0);
    assert_eq!(m["splits"]["success"], 2);
    let names: Vec<&str> = m["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["observation.state", "observation.images.top", "action"]
    );
    // --only-success (a blind pre-pass finds failures first) into a second store.
    let kept = d.path().join("kept");
    let o = ptpdata(&[
        "collect".as_ref(),
        "aloha-return".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--seed".as_ref(),
        "5".as_ref(),
        "--cameras".as_ref(),
        "right-wrist".as_ref(),
        "--only-success".as_ref(),
        "--out".as_ref(),
        kept.as_os_str(),
    ])
    .ok();
    assert!(o.stderr.contains("failures dropped"), "{}", o.stderr);
    assert_eq!(
        manifest(&kept)["features"][1]["name"],
        "observation.images.right_wrist"
    );
    // An existing store is not replaced without --overwrite.
    let o = ptpdata(&[
        "collect".as_ref(),
        "aloha-return".as_ref(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        store.as_os_str(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stderr);

    // Replaying the recorded actions of the same seeds reproduces the successes (open loop);
    // the scripted policy runs closed loop on other seeds.
    let ev = d.path().join("eval");
    let o = ptpdata(&[
        "eval".as_ref(),
        "--policy".as_ref(),
        format!("replay:{}", store.display()).as_ref(),
        "--seed".as_ref(),
        "0".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(r["successes"], 2, "{r}");
    assert!(
        ev.join("episodes.jsonl").is_file()
            && ev.join("rollout.png").is_file()
            && ev.join("summary.json").is_file()
    );
    let o = ptpdata(&[
        "eval".as_ref(),
        "--policy".as_ref(),
        "scripted".as_ref(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--seed".as_ref(),
        "77".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
    ])
    .ok();
    assert!(
        o.stdout.contains("success 1/1") && o.stdout.contains("95 % CI"),
        "{}",
        o.stdout
    );
    let o = ptpdata(&[
        "eval".as_ref(),
        "--policy".as_ref(),
        "runs/ptp".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("expected `scripted` or `replay:STORE`"),
        "{}",
        o.stderr
    );
}

#[test]
fn missing_assets_are_a_clear_error_and_write_nothing() {
    let d = tmp();
    let store = d.path().join("aloha");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .args(["collect", "aloha-return", "--episodes", "1", "--out"])
        .arg(&store)
        .env("PTPDATA_SIM_ASSETS", d.path().join("no-assets"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("no-assets/aloha/scene.xml: gym-aloha's MJCF not found; run scripts/setup.sh"),
        "{err}"
    );
    assert!(!store.exists() && temp_leftovers(d.path()).is_empty());
}
