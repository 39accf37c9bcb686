//! `ptpdata view`: episodes, cache entries and eval runs as rerun recordings, read back with
//! rerun-sdk (tests/e2e/py/check_rrd.py), and the PNG summary.

use crate::util::*;

fn rows(rrd: &std::path::Path, store: Option<(&std::path::Path, usize)>) -> serde_json::Value {
    let mut args: Vec<std::ffi::OsString> = vec![rrd.into()];
    if let Some((s, e)) = store {
        args.push(s.into());
        args.push(e.to_string().into());
    }
    let o = py("check_rrd.py", &args);
    assert_eq!(o.code, 0, "{}\n{}", o.stdout, o.stderr);
    serde_json::from_str(&o.stdout).unwrap()
}

#[test]
fn episode_cache_and_eval_recordings_read_back_with_rerun() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();

    // An episode: every camera frame, every element of every low-dim feature, on `frame`.
    let rrd = d.path().join("ep2.rrd");
    let o = ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        store.as_os_str(),
        "--episode".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        rrd.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let rep: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let frames = rep["frames"].as_u64().unwrap();
    assert_eq!(frames, 8, "{rep}");
    let r = rows(&rrd, Some((&store, 2)));
    let rows_of = |k: &str| r["rows"][k].as_u64();
    for e in [
        "/cameras/obs.agentview_image",
        "/cameras/obs.robot0_eye_in_hand_image",
        "/action/actions/6",
        "/state/obs.object/9",
        "/state/obs.robot0_eef_pos/2",
        "/reward/rewards/0",
    ] {
        assert_eq!(rows_of(e), Some(frames), "{e}: {r}");
    }
    assert_eq!(
        r["checked_series"], 7,
        "every action element equals the store's: {r}"
    );

    // A cache entry: the embedding's norm and 2-D projection over the episode.
    let o = ptpdata(&[
        "cache".as_ref(),
        "--encoder".as_ref(),
        "identity".as_ref(),
        "--lowdim-keys".as_ref(),
        "obs.object,obs.robot0_eef_pos".as_ref(),
        "--json".as_ref(),
        store.as_os_str(),
    ])
    .ok();
    let key = serde_json::from_str::<serde_json::Value>(&o.stdout).unwrap()["key"]
        .as_str()
        .unwrap()
        .to_string();
    let rrd = d.path().join("cache.rrd");
    ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        store.as_os_str(),
        "--episode".as_ref(),
        "2".as_ref(),
        "--cache".as_ref(),
        key[..8].as_ref(),
        "--out".as_ref(),
        rrd.as_os_str(),
    ])
    .ok();
    let r = rows(&rrd, None);
    for e in ["/embedding/norm/0", "/embedding/pca/0", "/embedding/pca/1"] {
        assert_eq!(r["rows"][e].as_u64(), Some(frames), "{e}: {r}");
    }
    assert_eq!(r["rows"]["/embedding/pca_path (static)"], 1, "{r}");

    // An eval run: one row per episode on the `episode` timeline, the strip as a static image.
    let ev = d.path().join("eval");
    ptpdata(&[
        "eval".as_ref(),
        "--policy".as_ref(),
        "scripted".as_ref(),
        "--episodes".as_ref(),
        "2".as_ref(),
        "--out".as_ref(),
        ev.as_os_str(),
    ])
    .ok();
    let rrd = d.path().join("eval.rrd");
    ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        ev.as_os_str(),
        "--out".as_ref(),
        rrd.as_os_str(),
    ])
    .ok();
    let r = rows(&rrd, None);
    for e in ["/eval/success", "/eval/steps", "/eval/outcome"] {
        assert_eq!(r["rows"][e].as_u64(), Some(2), "{e}: {r}");
    }
    assert_eq!(r["rows"]["/eval/rollout (static)"], 1, "{r}");

    // Bad input: an episode the store lacks, named with the count.
    let o = ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        store.as_os_str(),
        "--episode".as_ref(),
        "99".as_ref(),
        "--out".as_ref(),
        d.path().join("x.rrd").as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr
            .contains("episode 99 does not exist (the store has 5)"),
        "{}",
        o.stderr
    );
}

#[test]
fn png_summary_draws_cameras_and_curves() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let png = d.path().join("ep.png");
    let o = ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        store.as_os_str(),
        "--episode".as_ref(),
        "1".as_ref(),
        "--png".as_ref(),
        png.as_os_str(),
        "--json".as_ref(),
    ])
    .ok();
    let rep: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(rep["cameras"].as_array().unwrap().len(), 2, "{rep}");
    assert_eq!(rep["series"]["actions"], 7, "{rep}");
    // The image: a real PNG, 1000 px wide, not blank (camera pixels and curves drawn).
    let o = py("check_png.py", &[png.as_os_str(), "1000".as_ref()]);
    assert_eq!(o.code, 0, "{}\n{}", o.stdout, o.stderr);
    let o = ptpdata(&[
        "view".as_ref(),
        "--python".as_ref(),
        python().as_os_str(),
        store.as_os_str(),
        "--png".as_ref(),
        png.as_os_str(),
    ]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("--episode"), "{}", o.stderr);
}

/// Without `--python` (and with no PTPDATA_PYTHON or active venv), `view` finds the `.venv`
/// scripts/setup.sh made beside the binary's repository, not a bare `python3` without the package.
#[test]
fn view_finds_the_repositorys_venv_when_no_python_is_named() {
    let d = tmp();
    let src = fixture(d.path(), "good");
    let store = d.path().join("s");
    ingest(&src, &store, &[]).ok();
    let rrd = d.path().join("ep0.rrd");
    let o = run(std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .current_dir(d.path())
        .env_remove("PTPDATA_PYTHON")
        .env_remove("VIRTUAL_ENV")
        .env("PATH", "/usr/bin:/bin")
        .args([
            "view".as_ref(),
            store.as_os_str(),
            "--episode".as_ref(),
            "0".as_ref(),
        ])
        .args(["--out".as_ref(), rrd.as_os_str(), "--json".as_ref()]));
    assert_eq!(o.code, 0, "{}\n{}", o.stdout, o.stderr);
    assert!(rrd.is_file());
}
