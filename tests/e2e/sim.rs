//! `ptpdata collect` and `ptpdata eval` in MuJoCo (aloha-return, square-long).

use crate::util::*;
use std::path::Path;

/// `ptpdata eval --json` replaying the first two episodes of `store` (collected from seed 0) in
/// `task`, into `out`; the summary.
fn replay_two(store: &std::path::Path, task: &str, out: &std::path::Path) -> serde_json::Value {
    let o = ptpdata(&[
        "eval".as_ref(),
        "--task".as_ref(),
        task.as_ref(),
        "--policy".as_ref(),
        format!("replay:{}", store.display()).as_ref(),
        "--seed".as_ref(),
        "0".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    serde_json::from_str(&o.stdout).unwrap()
}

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
        [
            "observation.state",
            "observation.object",
            "observation.images.top",
            "action"
        ]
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
        manifest(&kept)["features"][2]["name"],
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
    let r = replay_two(&store, "aloha-return", &ev);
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
    // stderr is a pipe here, not a terminal: no progress bar, no `\r` lines in logs.
    assert!(!o.stderr.contains('\r'), "{:?}", o.stderr);
    let o = ptpdata(&[
        "eval".as_ref(),
        "--policy".as_ref(),
        "runs/ptp".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("expected `scripted`, `replay:STORE` or a run directory"),
        "{}",
        o.stderr
    );
}

#[test]
fn missing_assets_are_a_clear_error_and_write_nothing() {
    for (task, missing) in [
        (
            "aloha-return",
            "no-assets/aloha/scene.xml: gym-aloha's MJCF",
        ),
        (
            "square-long",
            "no-assets/robosuite/arenas/pegs_arena.xml: robosuite's MJCF",
        ),
    ] {
        let d = tmp();
        let store = d.path().join("store");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
            .args(["collect", task, "--episodes", "1", "--out"])
            .arg(&store)
            .env("PTPDATA_SIM_ASSETS", d.path().join("no-assets"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(&format!("{missing} not found; run scripts/setup.sh")),
            "{err}"
        );
        assert!(!store.exists() && temp_leftovers(d.path()).is_empty());
    }
}

#[test]
fn collect_validate_and_evaluate_square_long() {
    let d = tmp();
    let store = d.path().join("square");
    let o = ptpdata(&[
        "collect".as_ref(),
        "square-long".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--cameras".as_ref(),
        "agentview".as_ref(),
        "--out".as_ref(),
        store.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let rep: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(rep["task"], "square-long");
    assert_eq!(
        rep["memory"]["profile"].as_array().map(Vec::len),
        Some(5),
        "{rep}"
    );
    let spans: Vec<u64> = rep["memory"]["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["span"].as_u64().unwrap())
        .collect();
    assert_eq!(spans, [16, 61, 121, 301], "16 states 1, 4, 8, 20 apart");
    assert_eq!(rep["episodes_written"], 2);
    assert_eq!(rep["successes"], 2, "{rep}");
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();
    let m = manifest(&store);
    assert_eq!(m["fps"], 10.0);
    assert_eq!(m["dataset_name"], "square-long");
    assert_eq!(m["splits"]["success"], 2);
    assert_eq!(m["num_frames"], rep["frames"]);
    let feats: Vec<(String, serde_json::Value)> = m["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["name"].as_str().unwrap().to_string(), f["shape"].clone()))
        .collect();
    let want = [
        ("observation.eef_pos", serde_json::json!([3])),
        ("observation.eef_quat", serde_json::json!([4])),
        ("observation.gripper_qpos", serde_json::json!([2])),
        ("observation.object", serde_json::json!([7])),
        ("observation.past_act", serde_json::json!([10])),
        (
            "observation.images.agentview",
            serde_json::json!([84, 84, 3]),
        ),
        ("action", serde_json::json!([10])),
    ];
    assert_eq!(
        feats,
        want.iter()
            .map(|(n, s)| (n.to_string(), s.clone()))
            .collect::<Vec<_>>()
    );
    assert_eq!(m["env"]["sim"]["task"], "square-long");
    // Each episode's metadata says where the nut started and which peg was the target.
    let info = ptpdata(&["info".as_ref(), store.as_os_str(), "--json".as_ref()]).ok();
    assert!(info.stdout.contains("square-long"), "{}", info.stdout);

    // Replaying the recorded actions of the same seeds reproduces the successes; the scripted
    // policy runs closed loop on other seeds.
    let ev = d.path().join("eval");
    let r = replay_two(&store, "square-long", &ev);
    assert_eq!(r["task"], "square-long");
    assert_eq!(r["successes"], 2, "{r}");
    let first: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(ev.join("episodes.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert!(
        first["target_peg"].is_string() && first["nut_start"].is_array(),
        "{first}"
    );
    assert!(ev.join("rollout.png").is_file());
    let o = ptpdata(&[
        "eval".as_ref(),
        "--task".as_ref(),
        "square-long".as_ref(),
        "--policy".as_ref(),
        "scripted".as_ref(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--seed".as_ref(),
        "42".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
    ])
    .ok();
    assert!(o.stdout.contains("success 1/1"), "{}", o.stdout);

    // A trained stage-2 policy in closed loop: embeddings of the live frames through its cache
    // entry's encoder (identity on the low-dim features here), self-verified samples.
    let o = ptpdata(&[
        "cache".as_ref(),
        "--encoder".as_ref(),
        "identity".as_ref(),
        "--lowdim-keys".as_ref(),
        "observation.eef_pos,observation.eef_quat,observation.gripper_qpos".as_ref(),
        store.as_os_str(),
    ])
    .ok();
    let key = o.stdout.trim().to_string();
    let run = d.path().join("run");
    train_small_decoder(&store, &key, &run, "4", "8", "20", "8");
    let ev2 = d.path().join("eval-trained");
    let trained = |task: &str, extra: &[&str]| {
        let mut args: Vec<std::ffi::OsString> = [
            "eval",
            "--task",
            task,
            "--episodes",
            "2",
            "--max-steps",
            "12",
            "--denoise-steps",
            "3",
            "--sampler",
            "ddim",
            "--samples",
            "4",
            "--json",
            "--policy",
        ]
        .iter()
        .map(Into::into)
        .collect();
        args.push(run.clone().into());
        args.push("--out".into());
        args.push(ev2.clone().into());
        args.extend(extra.iter().map(Into::into));
        let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        ptpdata(&refs)
    };
    let store_s = store.to_str().unwrap();
    let r: serde_json::Value =
        serde_json::from_str(&trained("square-long", &["--store", store_s]).ok().stdout).unwrap();
    assert_eq!(r["episodes"], 2, "{r}");
    let lines = std::fs::read_to_string(ev2.join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2);
    for l in lines.lines() {
        let e: serde_json::Value = serde_json::from_str(l).unwrap();
        assert_eq!(e["steps"], 12, "{e}");
        // every plan after the first step was verified; the chosen sample scores no worse than
        // the samples' mean
        assert_eq!(e["verified_plans"], 11, "{e}");
        let (c, m) = (
            e["mean_chosen_score"].as_f64().unwrap(),
            e["mean_sample_score"].as_f64().unwrap(),
        );
        assert!(c <= m + 1e-9, "{e}");
    }
    assert!(ev2.join("rollout.png").is_file());
    // The same loop through a stage-1 image encoder trained on the collected frames: live
    // renders go through its crop and TorchScript module. Stage 1 takes the collectors'
    // `observation.*` low-dim features by default.
    let stage1 = d.path().join("stage1");
    ptpdata(&[
        "train".as_ref(),
        "encoder".as_ref(),
        store.as_os_str(),
        "--n-obs".as_ref(),
        "2".as_ref(),
        "--horizon".as_ref(),
        "8".as_ref(),
        "--steps".as_ref(),
        "2".as_ref(),
        "--batch".as_ref(),
        "4".as_ref(),
        "--backbone".as_ref(),
        "small-cnn".as_ref(),
        "--threads".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        stage1.as_os_str(),
    ])
    .ok();
    let spec: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(stage1.join("checkpoint/encoder.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        spec["lowdim"],
        serde_json::json!([
            "observation.eef_pos",
            "observation.eef_quat",
            "observation.gripper_qpos"
        ])
    );
    let o = ptpdata(&[
        "cache".as_ref(),
        "--encoder".as_ref(),
        stage1.as_os_str(),
        store.as_os_str(),
    ])
    .ok();
    let key = o.stdout.trim().lines().last().unwrap().to_string();
    let run2 = d.path().join("run-images");
    train_small_decoder(&store, &key, &run2, "2", "4", "3", "4");
    let ev3 = d.path().join("eval-images");
    let o = ptpdata(&[
        "eval".as_ref(),
        "--task".as_ref(),
        "square-long".as_ref(),
        "--policy".as_ref(),
        run2.as_os_str(),
        "--store".as_ref(),
        store.as_os_str(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--max-steps".as_ref(),
        "3".as_ref(),
        "--denoise-steps".as_ref(),
        "2".as_ref(),
        "--samples".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        ev3.as_os_str(),
    ])
    .ok();
    assert!(o.stdout.contains("success 0/1"), "{}", o.stdout);
    // The end-to-end baseline acts through its own encoder (its EMA export), no cache between.
    let e2e = d.path().join("run-e2e");
    ptpdata(&[
        "train".as_ref(),
        "policy".as_ref(),
        store.as_os_str(),
        "--end-to-end".as_ref(),
        "--n-obs".as_ref(),
        "4".as_ref(),
        "--horizon".as_ref(),
        "8".as_ref(),
        "--subsample".as_ref(),
        "2".as_ref(),
        "--steps".as_ref(),
        "2".as_ref(),
        "--batch".as_ref(),
        "2".as_ref(),
        "--layers".as_ref(),
        "1".as_ref(),
        "--width".as_ref(),
        "32".as_ref(),
        "--backbone".as_ref(),
        "small-cnn".as_ref(),
        "--threads".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        e2e.as_os_str(),
    ])
    .ok();
    let ev4 = d.path().join("eval-e2e");
    let o = ptpdata(&[
        "eval".as_ref(),
        "--task".as_ref(),
        "square-long".as_ref(),
        "--policy".as_ref(),
        e2e.as_os_str(),
        "--store".as_ref(),
        store.as_os_str(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--max-steps".as_ref(),
        "5".as_ref(),
        "--denoise-steps".as_ref(),
        "2".as_ref(),
        "--samples".as_ref(),
        "2".as_ref(),
        "--json".as_ref(),
        "--out".as_ref(),
        ev4.as_os_str(),
    ])
    .ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(r["episodes"], 1, "{r}");
    let line = std::fs::read_to_string(ev4.join("episodes.jsonl")).unwrap();
    let e: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    assert_eq!(e["steps"], 5, "{e}");
    // at stride 2 the first executed action enters the history at step 2: steps 2–4 verify
    assert_eq!(e["verified_plans"], 3, "{e}");
    // `predict` reads an end-to-end policy's observations from the store's cache of its own
    // encoder export, and says how to build it while there is none
    let predict = || {
        ptpdata(&[
            "predict".as_ref(),
            e2e.as_os_str(),
            "--store".as_ref(),
            store.as_os_str(),
            "--t".as_ref(),
            "6".as_ref(),
            "--samples".as_ref(),
            "2".as_ref(),
            "--steps".as_ref(),
            "2".as_ref(),
            "--json".as_ref(),
        ])
    };
    let o = predict();
    assert_ne!(o.code, 0);
    let export = e2e.join("checkpoint/encoder_ema.pt");
    assert!(
        o.stderr
            .contains(&format!("ptpdata cache --encoder {}", export.display())),
        "{}",
        o.stderr
    );
    ptpdata(&[
        "cache".as_ref(),
        "--encoder".as_ref(),
        export.as_os_str(),
        store.as_os_str(),
    ])
    .ok();
    let o = predict().ok();
    let p: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(
        (p["t"].clone(), p["samples"].clone()),
        (6.into(), 2.into()),
        "{p}"
    );
    assert_eq!(
        p["recorded"][0].as_array().unwrap().len(),
        p["actions"][0].as_array().unwrap().len()
    );

    let o = trained("square-long", &[]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("needs --store STORE"), "{}", o.stderr);
    // The policy's encoder takes square-long's state features, which aloha-return's
    // observations do not have.
    let o = trained("aloha-return", &["--store", store_s]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("observation.eef_pos"), "{}", o.stderr);
}

/// `ptpdata train decoder` with a one-layer, 32-wide model on one thread (quick, not good).
fn train_small_decoder(
    store: &Path,
    key: &str,
    out: &Path,
    n_obs: &str,
    horizon: &str,
    steps: &str,
    batch: &str,
) {
    ptpdata(&[
        "train".as_ref(),
        "decoder".as_ref(),
        store.as_os_str(),
        "--cache".as_ref(),
        key.as_ref(),
        "--n-obs".as_ref(),
        n_obs.as_ref(),
        "--horizon".as_ref(),
        horizon.as_ref(),
        "--steps".as_ref(),
        steps.as_ref(),
        "--layers".as_ref(),
        "1".as_ref(),
        "--width".as_ref(),
        "32".as_ref(),
        "--heads".as_ref(),
        "2".as_ref(),
        "--batch".as_ref(),
        batch.as_ref(),
        "--threads".as_ref(),
        "1".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
    ])
    .ok();
}
