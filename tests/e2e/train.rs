//! The training pipeline from the command line: stage 1 → cache → stage 2 → predict (the
//! demo), a kill -9 mid-training resumed to the same weights as an uninterrupted run, bad input.

use std::path::{Path, PathBuf};

use crate::util::*;

fn os(s: &str) -> &std::ffi::OsStr {
    s.as_ref()
}

/// A 6-episode demo store with a stage-1 encoder's cache; returns (store, cache key).
fn store_with_cache(d: &Path) -> (PathBuf, String) {
    let demo = d.join("demo");
    let o = ptpdata(&[
        os("demo"),
        os("--out"),
        demo.as_os_str(),
        os("--episodes"),
        os("6"),
        os("--encoder-steps"),
        os("12"),
        os("--decoder-steps"),
        os("12"),
    ])
    .ok();
    // the whole pipeline ran: a prediction with its verification scores
    assert!(o.stdout.contains("8 samples, chose"), "{}", o.stdout);
    let store = demo.join("store");
    assert!(demo.join("runs/stage1/checkpoint/encoder.pt").is_file());
    assert!(demo.join("runs/ptp/loss.png").is_file());
    let l: serde_json::Value = serde_json::from_str(
        &ptpdata(&[os("cache"), os("list"), store.as_os_str(), os("--json")])
            .ok()
            .stdout,
    )
    .unwrap();
    let e = &l.as_array().unwrap()[0];
    assert_eq!(
        e["embedding_dim"],
        2 * 64 + 9,
        "the paper's 137-d embedding"
    );
    (store, e["key"].as_str().unwrap().to_string())
}

fn train_args<'a>(
    store: &'a Path,
    key: &'a str,
    out: &'a Path,
    extra: &[&'a str],
) -> Vec<&'a std::ffi::OsStr> {
    let mut a: Vec<&std::ffi::OsStr> = vec![
        os("train"),
        os("decoder"),
        store.as_os_str(),
        os("--cache"),
        os(key),
        os("--out"),
        out.as_os_str(),
        os("--n-obs"),
        os("8"),
        os("--horizon"),
        os("16"),
        os("--layers"),
        os("1"),
        os("--width"),
        os("32"),
        os("--batch"),
        os("8"),
        os("--threads"),
        os("1"),
        os("-q"),
    ];
    a.extend(extra.iter().map(|s| os(s)));
    a
}

/// `ptpdata predict RUN --store STORE` at episode 2, step 10, as JSON.
fn predict(run: &Path, store: &Path, samples: &str, steps: &str) -> serde_json::Value {
    let o = ptpdata(&[
        os("predict"),
        run.as_os_str(),
        os("--store"),
        store.as_os_str(),
        os("--episode"),
        os("2"),
        os("--t"),
        os("10"),
        os("--samples"),
        os(samples),
        os("--steps"),
        os(steps),
        os("--json"),
    ])
    .ok();
    serde_json::from_str(&o.stdout).unwrap()
}

#[test]
fn pipeline_resume_after_kill_and_bad_input() {
    let d = tmp();
    let (store, key) = store_with_cache(d.path());

    // uninterrupted
    let straight = d.path().join("straight");
    ptpdata(&train_args(
        &store,
        &key,
        &straight,
        &["--steps", "300", "--ckpt-every", "10"],
    ))
    .ok();

    // a second training into the same run without --resume is refused, not trained over
    let again = train_args(&store, &key, &straight, &["--steps", "3"]);
    let o = ptpdata(&again);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr
            .contains("already holds a run (checkpoint at step 300)")
            && o.stderr.contains("--resume")
            && o.stderr.contains("--overwrite"),
        "{}",
        o.stderr
    );
    let kept = std::fs::read(straight.join("checkpoint/weights.safetensors")).unwrap();
    {
        // --overwrite replaces it (into a copy: `straight` is compared below)
        let copy = d.path().join("overwritten");
        std::fs::create_dir_all(copy.join("checkpoint-7")).unwrap();
        std::fs::copy(straight.join("metrics.csv"), copy.join("metrics.csv")).unwrap();
        let mut over = train_args(&store, &key, &copy, &["--steps", "3", "--overwrite"]);
        over.push(os("--json"));
        let r: serde_json::Value = serde_json::from_str(&ptpdata(&over).ok().stdout).unwrap();
        assert_eq!(r["resumed_from"], 0, "{r}");
        assert!(
            !copy.join("checkpoint-7").exists(),
            "the old run's checkpoints are gone"
        );
        let rows = std::fs::read_to_string(copy.join("metrics.csv")).unwrap();
        assert_eq!(rows.lines().count(), 1 + 3, "{rows}");
    }
    assert_eq!(
        std::fs::read(straight.join("checkpoint/weights.safetensors")).unwrap(),
        kept
    );

    // killed after a checkpoint, then resumed
    let split = d.path().join("split");
    let args = train_args(
        &store,
        &key,
        &split,
        &["--steps", "300", "--ckpt-every", "10"],
    );
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .args(&args)
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let mut killed_at = None;
    while t0.elapsed() < std::time::Duration::from_secs(60) {
        if let Ok(b) = std::fs::read(split.join("checkpoint/config.json")) {
            let step = serde_json::from_slice::<serde_json::Value>(&b)
                .ok()
                .and_then(|v| v["step"].as_u64());
            if step.is_some_and(|s| (20..300).contains(&s)) {
                child.kill().unwrap();
                killed_at = step;
                break;
            }
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let _ = child.wait();
    assert!(
        killed_at.is_some(),
        "training finished before it could be killed"
    );
    let mut resume = args.clone();
    resume.push(os("--resume"));
    resume.push(os("--json"));
    let r: serde_json::Value = serde_json::from_str(&ptpdata(&resume).ok().stdout).unwrap();
    assert!(r["resumed_from"].as_u64().unwrap() >= 20, "{r}");
    assert_eq!(r["step"], 300);
    for f in [
        "weights.safetensors",
        "train.safetensors",
        "optimizer.safetensors",
    ] {
        assert!(
            std::fs::read(straight.join("checkpoint").join(f)).unwrap()
                == std::fs::read(split.join("checkpoint").join(f)).unwrap(),
            "{f}: the resumed run differs from the uninterrupted one"
        );
    }

    // predict with the trained policy: N samples scored against the executed past
    let p = predict(&split, &store, "5", "10");
    assert_eq!(p["scores"].as_array().unwrap().len(), 5);
    assert_eq!(p["actions"].as_array().unwrap().len(), 1);
    assert_eq!(
        p["recorded"].as_array().unwrap()[0]
            .as_array()
            .unwrap()
            .len(),
        7
    );

    // bad input
    let bad = d.path().join("bad");
    let o = ptpdata(&train_args(
        &store,
        &key,
        &bad,
        &["--steps", "2", "--ptp", "7"],
    ));
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("--ptp 7"), "{}", o.stderr);
    let o = ptpdata(&train_args(&store, "ffffffff", &bad, &["--steps", "2"]));
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("no cache entry \"ffffffff\""),
        "{}",
        o.stderr
    );
    let mut wider = train_args(&store, &key, &split, &["--steps", "310", "--resume"]);
    let w = wider.iter().position(|a| *a == "--width").unwrap();
    wider[w + 1] = os("48");
    let o = ptpdata(&wider);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("cannot resume")
            && o.stderr.contains("width 32")
            && o.stderr.contains("width 48"),
        "{}",
        o.stderr
    );
    assert!(
        !o.stderr.contains("frame #"),
        "no libtorch backtrace: {}",
        o.stderr
    );
    // a strided history (--subsample 4: 8 observations spanning 29 steps): recorded in the
    // checkpoint, followed by predict, and a dense resume of it refused
    let strided = d.path().join("strided");
    ptpdata(&train_args(
        &store,
        &key,
        &strided,
        &["--steps", "3", "--subsample", "4"],
    ))
    .ok();
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(strided.join("checkpoint/config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["subsample"], 4);
    let p = predict(&strided, &store, "3", "5");
    assert_eq!(p["scores"].as_array().unwrap().len(), 3);
    let o = ptpdata(&train_args(
        &store,
        &key,
        &strided,
        &["--steps", "5", "--resume"],
    ));
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("history stride (subsample) 4") && o.stderr.contains("have 1"),
        "{}",
        o.stderr
    );

    // --keep-best: the checkpoint at the lowest validation loss, named in the report
    let best = d.path().join("best");
    let o = ptpdata(&train_args(
        &store,
        &key,
        &best,
        &[
            "--steps",
            "30",
            "--val-every",
            "10",
            "--keep-best",
            "--json",
        ],
    ))
    .ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    let at = r["best_val"][1].as_u64().unwrap();
    assert!([10, 20, 30].contains(&at), "{r}");
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(best.join("checkpoint-best/config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg["step"].as_u64(), Some(at));

    // the end-to-end baseline (encoder in the loop at n_obs 8) and caching a stage-1 run by its
    // directory
    let e2e = d.path().join("e2e");
    let o = ptpdata(&[
        os("train"),
        os("policy"),
        store.as_os_str(),
        os("--end-to-end"),
        os("--out"),
        e2e.as_os_str(),
        os("--n-obs"),
        os("8"),
        os("--horizon"),
        os("16"),
        os("--backbone"),
        os("small-cnn"),
        os("--steps"),
        os("3"),
        os("--batch"),
        os("2"),
        os("--layers"),
        os("1"),
        os("--width"),
        os("32"),
        os("--json"),
    ])
    .ok();
    let r: serde_json::Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(r["step"], 3);
    assert!(e2e.join("checkpoint/encoder.pt").is_file());
    let stage1 = store.parent().unwrap().join("runs/stage1");
    let o = ptpdata(&[
        os("cache"),
        os("--encoder"),
        stage1.as_os_str(),
        store.as_os_str(),
    ])
    .ok();
    assert!(
        o.stderr.contains("cache hit"),
        "the run directory is the same encoder: {}",
        o.stderr
    );

    // the store changes: its old cache is stale and refused
    let src = store.parent().unwrap().join("demo.hdf5");
    ingest(&src, &store, &["--append"]).ok();
    let o = ptpdata(&train_args(&store, &key, &bad, &["--steps", "2"]));
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("was built for store content"),
        "{}",
        o.stderr
    );
}
