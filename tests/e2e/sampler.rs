//! `ptpdata sample`: Diffusion Policy parity over a grid, windows of a robomimic store, bad specs.

use crate::util::*;

#[test]
fn windows_match_the_numpy_diffusion_policy_port_over_the_grid() {
    let d = tmp();
    let src = fixture(d.path(), "lowdim_random");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let o = py(
        "dp_sampler.py",
        &[
            env!("CARGO_BIN_EXE_ptpdata").as_ref(),
            store.as_os_str(),
            "obs.pos,obs.vel".as_ref(),
            "actions".as_ref(),
        ],
    );
    assert!(
        o.code == 0 && o.stdout.starts_with("OK 162"),
        "parity failed:\n{}\n{}",
        o.stdout,
        o.stderr
    );
}

#[test]
fn sample_shows_windows_and_masks_of_a_robomimic_store() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let args = [
        "--n-obs",
        "2",
        "--horizon",
        "4",
        "--pad-before",
        "1",
        "--pad-after",
        "2",
        "--obs",
        "obs.robot0_eef_pos,obs.object",
    ];
    let mut a: Vec<&str> = vec!["sample", store.to_str().unwrap()];
    a.extend(args);
    let human = ptpdata(&a).ok();
    assert!(
        human
            .stdout
            .contains("window 0: episode 0 t=0 start=-1 dp_index=[0, 3, 1, 4]"),
        "{}",
        human.stdout
    );
    assert!(
        human.stdout.contains("obs_is_pad    10") && human.stdout.contains("action_is_pad 1000"),
        "{}",
        human.stdout
    );
    a.extend(["--json", "--all", "--contents"]);
    let j: serde_json::Value = serde_json::from_str(&ptpdata(&a).ok().stdout).unwrap();
    // demo lengths 5, 7, 8, 9, 7 (demo_0, 2, 10, 11, 100): windows = len - 4 + 2 + 1 + 1 each
    assert_eq!(j["windows"], 5 + 7 + 8 + 9 + 7);
    assert_eq!(j["episodes"], 5);
    let w0 = &j["shown"][0];
    assert_eq!(w0["obs_rows"], serde_json::json!([0, 0]));
    assert_eq!(w0["action_rows"], serde_json::json!([0, 0, 1, 2]));
    assert_eq!(w0["obs"][0].as_array().unwrap().len(), 2 * 3);
    assert_eq!(w0["actions"].as_array().unwrap().len(), 4 * 7);
    // the last window of the last episode runs past its end
    let last = &j["shown"][35];
    assert_eq!(last["episode_index"], 4);
    assert_eq!(
        last["action_is_pad"],
        serde_json::json!([false, false, true, true])
    );
    // the valid split holds only demo_100
    let mut v = a.clone();
    v.extend(["--split", "valid"]);
    let j: serde_json::Value = serde_json::from_str(&ptpdata(&v).ok().stdout).unwrap();
    assert_eq!(j["windows"], 7);
    assert_eq!(j["shown"][0]["episode_index"], 4);
}

#[test]
fn bad_specs_and_features_are_clear_errors() {
    let d = tmp();
    let src = fixture(d.path(), "lowdim_random");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let s = store.to_str().unwrap();
    let o = ptpdata(&[
        "sample",
        s,
        "--n-obs",
        "30",
        "--horizon",
        "45",
        "--pad-before",
        "0",
        "--pad-after",
        "0",
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("no episode can hold a window of 45 steps")
            && o.stderr.contains("longest selected episode has"),
        "{}",
        o.stderr
    );
    let o = ptpdata(&[
        "sample",
        s,
        "--n-obs",
        "4",
        "--horizon",
        "8",
        "--pad-before",
        "0",
        "--pad-after",
        "0",
    ])
    .ok();
    assert!(
        o.stderr
            .contains("warning: 2 of 8 episodes are shorter than one window"),
        "{}",
        o.stderr
    );
    let o = ptpdata(&["sample", s, "--obs", "obs.nope"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("obs.nope") && o.stderr.contains("obs.pos"),
        "{}",
        o.stderr
    );
    let o = ptpdata(&["sample", s, "--n-obs", "4", "--horizon", "2"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("horizon (2) must be at least n_obs (4)"),
        "{}",
        o.stderr
    );
    let o = ptpdata(&["sample", s, "--split", "train"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("no split \"train\""), "{}", o.stderr);
    let img = fixture(d.path(), "good");
    let store2 = d.path().join("img");
    ingest(&img, &store2, &[]).ok();
    let o = ptpdata(&[
        "sample",
        store2.to_str().unwrap(),
        "--obs",
        "obs.agentview_image",
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("cannot be sampled as a vector") && o.stderr.contains("embedding cache"),
        "{}",
        o.stderr
    );
}

/// Without pads given, `sample` shows the windows `train` samples (`WindowSpec::training`): one
/// anchored at every step from the episode's first, the history padded before it.
#[test]
fn sample_defaults_to_the_windows_train_uses() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let s = store.to_str().unwrap();
    let o = ptpdata(&[
        "sample",
        s,
        "--json",
        "--n-obs",
        "3",
        "--horizon",
        "6",
        "--subsample",
        "2",
    ])
    .ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(j["spec"]["pad_before"], 5, "n_obs * subsample - 1");
    assert_eq!(j["spec"]["pad_after"], 3, "horizon - n_obs");
    let first = &j["shown"][0];
    assert_eq!(
        (first["episode_index"].as_u64(), first["t"].as_i64()),
        (Some(0), Some(0))
    );
    // Explicit pads still win.
    let o = ptpdata(&[
        "sample",
        s,
        "--json",
        "--n-obs",
        "2",
        "--horizon",
        "4",
        "--pad-before",
        "0",
        "--pad-after",
        "0",
    ])
    .ok();
    let j: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(
        (
            j["spec"]["pad_before"].as_u64(),
            j["spec"]["pad_after"].as_u64()
        ),
        (Some(0), Some(0))
    );
}
