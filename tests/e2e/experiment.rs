//! `ptpdata experiment`: the whole comparison on a tiny square-long set — every variant gets a
//! decision accuracy, closed-loop successes with intervals and outcomes; a rerun redoes nothing.
//! With `--obs image`, the end-to-end baseline gets the wall time of stage 1 + cache + stage 2.

use crate::util::*;

#[test]
fn a_tiny_experiment_reports_every_variant_and_a_rerun_redoes_nothing() {
    let d = tmp();
    let out = d.path().join("exp");
    let args = experiment_args(
        &[
            "square-long",
            "--obs",
            "lowdim",
            "--quick",
            "--episodes",
            "6",
            "--test-episodes",
            "4",
            "--steps",
            "24",
            "--eval-episodes",
            "1",
            "--layers",
            "1",
            "--width",
            "32",
        ],
        &out,
    );
    let o = ptpdata(&args).ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let names = variant_names(&r);
    assert_eq!(names, ["h2", "h16-noptp", "h16-ptp", "h16-ptp-quarter"]);
    for v in r["variants"].as_array().unwrap() {
        let off = &v["offline"];
        let acc = off["decision_accuracy"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&acc), "{v}");
        assert!(off["ci95"][0].as_f64().unwrap() <= off["ci95"][1].as_f64().unwrap());
        assert!(off["val_loss_future"].as_f64().unwrap() > 0.0);
        let s1 = &v["closed_loop"]["samples_1"];
        assert_eq!(s1["episodes"], 1, "{v}");
        assert!(s1["ci95"].is_array() && s1["outcomes"].is_object());
        let ptp = v["name"].as_str().unwrap().starts_with("h16-ptp");
        assert_eq!(v["closed_loop"]["samples_8"].is_object(), ptp, "{v}");
        assert!(v["recipe"]["grad_clip"].is_null());
        assert_eq!(v["recipe"]["action_norm"], "dp-abs-pose");
    }
    assert_eq!(r["variants"][3]["steps"], 6, "the quarter checkpoint");
    assert_eq!(r["plan"]["dropout"], 0.1, "a low-dim --quick run's dropout");
    // paired: every row against h2 (PTP rows also against no-PTP), 8 samples against 1
    let pairs: Vec<(String, String)> = r["paired"]["decision_accuracy"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!(c["units"], 4, "{c}");
            let p = c["sign_test_p"].as_f64().unwrap();
            assert!(p > 0.0 && p <= 1.0, "{c}");
            (c["row"].to_string(), c["against"].to_string())
        })
        .collect();
    assert_eq!(pairs.len(), 5, "{pairs:?}");
    assert!(pairs.contains(&("\"h16-ptp\"".into(), "\"h16-noptp\"".into())));
    let ver = r["paired"]["verification"].as_array().unwrap();
    assert_eq!(ver.len(), 2, "h16-ptp and its quarter checkpoint");
    assert!(ver.iter().all(|c| c["units"] == 1));
    // success: no-PTP against h2; PTP and its quarter, 1 and 8 samples, against h2 and no-PTP
    assert_eq!(r["paired"]["success"].as_array().unwrap().len(), 9);
    // validated only at its last step, the best checkpoint is the final one: no extra row
    assert_eq!(r["best_checkpoint"]["step"], 24, "{}", r["best_checkpoint"]);
    assert_eq!(r["best_checkpoint"]["evaluated"], false);
    assert!(out
        .join("runs/h16-ptp/checkpoint-best/config.json")
        .is_file());
    assert_eq!(r["variants"][1]["subsample"], 8);
    // per-episode outcome and target in the closed-loop records
    let ep = std::fs::read_to_string(out.join("eval/h16-ptp-s8/episodes.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(ep.lines().next().unwrap()).unwrap();
    assert!(
        line["outcome"].is_string() && line["target_peg"].is_string(),
        "{line}"
    );
    for f in ["results.json", "results.md", "results.png", "commands.txt"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| h16, PTP |"), "{md}");
    // everything is done: the rerun runs no step and gives the same table
    let commands = std::fs::read_to_string(out.join("commands.txt")).unwrap();
    let again = ptpdata(&args).ok();
    assert_eq!(
        std::fs::read_to_string(out.join("commands.txt")).unwrap(),
        commands
    );
    let r2: serde_json::Value = serde_json::from_str(&again.stdout).unwrap();
    assert_eq!(r2["variants"], r["variants"]);
    // h16 PTP's training step run again (its marker gone): what was made from it — its offline measures and
    // evaluations, the quarter checkpoint's too — is redone, the old results kept aside; h2's
    // and no-PTP's are not
    std::fs::remove_file(out.join("done/train-h16-ptp.json")).unwrap();
    ptpdata(&args).ok();
    let now = std::fs::read_to_string(out.join("commands.txt")).unwrap();
    let redone: Vec<&str> = now[commands.len()..]
        .lines()
        .map(|l| l.split_whitespace().nth(1).unwrap())
        .collect();
    assert_eq!(redone, ["train", "eval", "eval", "eval", "eval"], "{now}");
    assert!(!now[commands.len()..].contains("runs/h2"));
    let stale: Vec<String> = std::fs::read_dir(out.join("stale"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    for s in [
        "h16-ptp-s1-",
        "h16-ptp-quarter-s8-",
        "eval-h16-ptp-s8-",
        "offline-h16-ptp-",
    ] {
        assert!(stale.iter().any(|n| n.starts_with(s)), "{s} in {stale:?}");
    }
    assert!(!stale.iter().any(|n| n.contains("h2")), "{stale:?}");
}

#[test]
fn bad_arguments_are_refused_before_anything_is_collected_or_written() {
    let d = tmp();
    let out = d.path().join("exp");
    let o = ptpdata(&[
        "experiment".as_ref(),
        "square-long".as_ref(),
        "--variants".as_ref(),
        "h16-ptp,h32".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("\"h32\"") && o.stderr.contains("h16-noptp"),
        "{}",
        o.stderr
    );
    assert!(
        !out.exists(),
        "a refused experiment wrote {}",
        out.display()
    );
    // the end-to-end baseline is an image policy, and its budget is h16-ptp's wall time
    for (obs, variants, why) in [
        ("lowdim", "h16-ptp,h16-e2e", "needs --obs image"),
        ("image", "h2,h16-e2e", "needs h16-ptp too"),
    ] {
        let o = ptpdata(&[
            "experiment".as_ref(),
            "square-long".as_ref(),
            "--obs".as_ref(),
            obs.as_ref(),
            "--variants".as_ref(),
            variants.as_ref(),
            "--out".as_ref(),
            out.as_os_str(),
        ]);
        assert_eq!(o.code, 2, "{}", o.stderr);
        assert!(o.stderr.contains(why), "{}", o.stderr);
        assert!(!out.exists());
    }
    // a store that is not a square-long collection (a robomimic ingest) is named and refused
    let store = d.path().join("store");
    ingest(&demo_hdf5(d.path(), 2), &store, &[]).ok();
    let o = ptpdata(&[
        "experiment".as_ref(),
        "square-long".as_ref(),
        "--store".as_ref(),
        store.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains(&store.display().to_string()) && o.stderr.contains("env.sim.task"),
        "{}",
        o.stderr
    );
    assert!(!out.exists());
}

#[test]
fn an_image_experiment_trains_the_end_to_end_baseline_for_the_cached_runs_wall_time() {
    let d = tmp();
    let out = d.path().join("exp");
    let args = experiment_args(
        &[
            "square-long",
            "--obs",
            "image",
            "--quick",
            "--episodes",
            "4",
            "--test-episodes",
            "3",
            "--steps",
            "12",
            "--stage1-steps",
            "4",
            "--layers",
            "1",
            "--width",
            "32",
            "--variants",
            "h16-ptp,h16-e2e",
            "--offline-only",
        ],
        &out,
    );
    let o = ptpdata(&args).ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let names = variant_names(&r);
    assert_eq!(names, ["h16-ptp", "h16-ptp-quarter", "h16-e2e"]);
    assert_eq!(
        r["plan"]["dropout"], 0.3,
        "an image --quick run keeps the paper's dropout"
    );
    let e2e = &r["variants"][2];
    assert!(
        e2e["offline"]["decision_accuracy"].as_f64().is_some(),
        "{e2e}"
    );
    assert!(e2e["offline"]["train_loss_future"].is_null(), "{e2e}");
    assert_eq!(e2e["subsample"], r["variants"][0]["subsample"]);
    // its budget is what stage 1, the training store's cache and h16 PTP's stage 2 took …
    let info = &r["end_to_end"];
    let secs = |k: &str| info[k].as_f64().unwrap();
    let budget = secs("budget_seconds");
    assert!(
        (budget - secs("stage1_seconds") - secs("cache_seconds") - secs("stage2_seconds")).abs()
            < 1e-6,
        "{info}"
    );
    assert!(secs("probe_steps_per_s") > 0.0, "{info}");
    // … and it trained no longer than that (one step past the limit at most)
    let steps = info["steps"].as_u64().unwrap();
    assert!(steps >= 1 && steps <= info["planned_steps"].as_u64().unwrap());
    assert_eq!(e2e["steps"].as_u64().unwrap(), steps);
    let cfg: serde_json::Value = serde_json::from_slice(
        &std::fs::read(out.join("runs/h16-e2e/checkpoint/config.json")).unwrap(),
    )
    .unwrap();
    assert!(cfg["cache_key"].is_null() && cfg["image"].is_object());
    assert_eq!(cfg["ptp"], "full");
    let cached = r["variants"][0]["time_offset_seconds"].as_f64().unwrap();
    assert!(cached > 0.0 && e2e["time_offset_seconds"] == 0.0);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("end to end"), "{md}");
    // the rerun runs nothing again
    let commands = std::fs::read_to_string(out.join("commands.txt")).unwrap();
    let again = ptpdata(&args).ok();
    assert_eq!(
        std::fs::read_to_string(out.join("commands.txt")).unwrap(),
        commands
    );
    let r2: serde_json::Value = serde_json::from_str(&again.stdout).unwrap();
    assert_eq!(r2["variants"], r["variants"]);
    assert_eq!(r2["end_to_end"], r["end_to_end"]);
}

/// `experiment FLAGS --json --out OUT`.
fn experiment_args(flags: &[&str], out: &std::path::Path) -> Vec<std::ffi::OsString> {
    std::iter::once("experiment")
        .chain(flags.iter().copied())
        .chain(["--json", "--out"])
        .map(Into::into)
        .chain([out.as_os_str().to_owned()])
        .collect()
}

/// The rows of results.json, in order.
fn variant_names(r: &serde_json::Value) -> Vec<&str> {
    r["variants"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["name"].as_str().unwrap())
        .collect()
}
