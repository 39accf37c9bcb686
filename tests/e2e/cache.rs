//! `ptpdata cache` end to end: a real TorchScript encoder (the trainer's ResNet-18 / small CNN,
//! traced and saved) over a store ingested from a robomimic file; hit, incremental build after
//! `--append`, kill -9 and resume, list / verify / gc, bad input.

use std::path::{Path, PathBuf};

use ptpdata_trainer::models::{Backbone, EncoderConfig, ObsEncoder};
use ptpdata_trainer::tch::{self, nn};

use crate::util::*;

const CAMS: [&str; 2] = ["obs.agentview_image", "obs.robot0_eye_in_hand_image"];

/// Saves a traced two-camera encoder to `dir/NAME.pt` with its input spec beside it.
fn encoder(dir: &Path, name: &str, backbone: Backbone, output_dim: usize) -> PathBuf {
    tch::manual_seed(7);
    let vs = nn::VarStore::new(tch::Device::Cpu);
    let enc = ObsEncoder::new(
        &vs.root(),
        EncoderConfig {
            backbone,
            feature_dim: 16,
            ..EncoderConfig::paper(2, 0)
        },
    );
    let p = dir.join(format!("{name}.pt"));
    enc.trace(&vs).unwrap().save(&p).unwrap();
    let spec = serde_json::json!({
        "images": CAMS.iter().map(|c| serde_json::json!({"feature": c, "crop": [76, 76]})).collect::<Vec<_>>(),
        "append": ["obs.robot0_eef_pos"],
        "output_dim": output_dim,
    });
    std::fs::write(p.with_extension("json"), spec.to_string()).unwrap();
    p
}

/// A demo store of `episodes` episodes, one per part (so one cache shard each).
fn demo_store(dir: &Path, episodes: usize) -> (PathBuf, PathBuf) {
    let src = demo_hdf5(dir, episodes);
    let store = dir.join("store");
    ingest(&src, &store, &["--part-mib", "1"]).ok();
    (src, store)
}

fn cache_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let mut a: Vec<&std::ffi::OsStr> = vec!["cache".as_ref()];
    a.extend_from_slice(args);
    a.push("--json".as_ref());
    let o = ptpdata(&a).ok();
    serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", o.stdout))
}

#[test]
fn build_hit_append_list_verify_gc() {
    let d = tmp();
    let (src, store) = demo_store(d.path(), 4);
    let ckpt = encoder(d.path(), "enc", Backbone::SmallCnn, 32);
    let first = cache_json(&[
        "--encoder".as_ref(),
        ckpt.as_os_str(),
        store.as_os_str(),
        "--threads".as_ref(),
        "1".as_ref(),
    ]);
    assert_eq!(first["outcome"], "built");
    assert_eq!(first["embedding_dim"], 35);
    let frames = manifest(&store)["num_frames"].as_u64().unwrap();
    assert_eq!(first["encoded_frames"], frames);
    let key = first["key"].as_str().unwrap().to_string();

    // the same encoder again: a hit, and the plain output is just the key
    let o = ptpdata(&[
        "cache".as_ref(),
        "--encoder".as_ref(),
        ckpt.as_os_str(),
        store.as_os_str(),
    ])
    .ok();
    assert_eq!(o.stdout.trim(), key);
    assert!(o.stderr.contains("cache hit"), "{}", o.stderr);
    // the store is still a valid store with a cache inside
    ptpdata(&["validate".as_ref(), store.as_os_str()]).ok();

    // the store gains episodes: a new key, the old shards re-used, only new frames encoded
    ingest(&src, &store, &["--append", "--part-mib", "1"]).ok();
    let second = cache_json(&["--encoder".as_ref(), ckpt.as_os_str(), store.as_os_str()]);
    assert_ne!(second["key"], first["key"]);
    assert_eq!(second["reused_frames"], frames);
    assert_eq!(second["encoded_frames"], frames);
    let key2 = second["key"].as_str().unwrap().to_string();

    let l = cache_json(&["list".as_ref(), store.as_os_str()]);
    let status = |k: &str| {
        l.as_array()
            .unwrap()
            .iter()
            .find(|e| e["key"] == k)
            .map(|e| e["status"].as_str().unwrap().to_string())
    };
    assert_eq!(status(&key).as_deref(), Some("stale"));
    assert_eq!(status(&key2).as_deref(), Some("complete"));
    let o = ptpdata(&["cache".as_ref(), "list".as_ref(), store.as_os_str()]).ok();
    assert!(
        o.stdout.contains(&key2) && o.stdout.contains("torchscript"),
        "{}",
        o.stdout
    );

    // verify: the stale one has a problem (exit 1), the current one is fine
    let o = ptpdata(&[
        "cache".as_ref(),
        "verify".as_ref(),
        store.as_os_str(),
        key2[..8].as_ref(),
    ])
    .ok();
    assert!(o.stdout.contains("OK"), "{}", o.stdout);
    let o = ptpdata(&["cache".as_ref(), "verify".as_ref(), store.as_os_str()]);
    assert_eq!(o.code, 1, "{}", o.stdout);
    assert!(o.stdout.contains("stale"), "{}", o.stdout);

    // gc removes the stale entry only
    let g = cache_json(&["gc".as_ref(), store.as_os_str(), "--dry-run".as_ref()]);
    assert_eq!(g["removed"], serde_json::json!([key]));
    assert!(
        store.join("cache").join(&key).exists(),
        "dry run removes nothing"
    );
    let g = cache_json(&["gc".as_ref(), store.as_os_str()]);
    assert_eq!(g["removed"], serde_json::json!([key]));
    assert!(!store.join("cache").join(&key).exists());
    ptpdata(&["cache".as_ref(), "verify".as_ref(), store.as_os_str()]).ok();

    // another checkpoint: a new entry beside the old one
    let other = encoder(d.path(), "other", Backbone::SmallCnn, 32);
    let third = cache_json(&["--encoder".as_ref(), other.as_os_str(), store.as_os_str()]);
    assert_eq!(third["reused_frames"], 0);
    assert_eq!(
        cache_json(&["list".as_ref(), store.as_os_str()])
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let g = cache_json(&[
        "gc".as_ref(),
        store.as_os_str(),
        "--keep".as_ref(),
        key2[..10].as_ref(),
    ]);
    assert_eq!(g["removed"], serde_json::json!([third["key"]]));

    // damage is found
    let raw = store.join("cache").join(&key2).join("embeddings.bin");
    let mut b = std::fs::read(&raw).unwrap();
    b[100] ^= 1;
    std::fs::write(&raw, b).unwrap();
    let o = ptpdata(&[
        "cache".as_ref(),
        "verify".as_ref(),
        store.as_os_str(),
        key2.as_ref(),
    ]);
    assert_eq!(o.code, 1);
    assert!(o.stdout.contains("embeddings.bin: blake3"), "{}", o.stdout);
}

#[test]
fn kill_9_mid_build_resumes_and_completes() {
    let d = tmp();
    let (_, store) = demo_store(d.path(), 10);
    let ckpt = encoder(d.path(), "resnet", Backbone::Resnet18, 32);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_ptpdata"))
        .args(["cache", "-q", "--threads", "1", "--batch", "8", "--encoder"])
        .arg(&ckpt)
        .arg(&store)
        .spawn()
        .unwrap();
    let cache = store.join("cache");
    let t0 = std::time::Instant::now();
    let mut killed = false;
    while t0.elapsed() < std::time::Duration::from_secs(60) {
        let staged = std::fs::read_dir(&cache)
            .into_iter()
            .flatten()
            .flatten()
            .find(|e| e.file_name().to_string_lossy().starts_with(".building-"))
            .map(|e| e.path().join("shards"));
        let n = staged
            .and_then(|s| std::fs::read_dir(s).ok())
            .map(|r| {
                r.flatten()
                    .filter(|e| e.file_name().to_string_lossy().ends_with(".parquet"))
                    .count()
            })
            .unwrap_or(0);
        if n >= 2 {
            child.kill().unwrap(); // SIGKILL
            killed = true;
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let _ = child.wait();
    assert!(
        killed,
        "the build finished before it could be killed; make the store larger"
    );
    // readers see no entry, `list` shows the interrupted build
    let l = cache_json(&["list".as_ref(), store.as_os_str()]);
    let l = l.as_array().unwrap();
    assert_eq!(l.len(), 1);
    assert_eq!(l[0]["status"], "interrupted", "no process holds its lock");
    // damage the staged shards: one bit flip, one truncation; the resume must rebuild both
    let staging = std::fs::read_dir(&cache)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with(".building-"))
        .unwrap()
        .path();
    let mut shards: Vec<PathBuf> = std::fs::read_dir(staging.join("shards"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    shards.sort();
    let mut b = std::fs::read(&shards[0]).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0x10;
    std::fs::write(&shards[0], &b).unwrap();
    let flipped = b;
    let b = std::fs::read(&shards[1]).unwrap();
    std::fs::write(&shards[1], &b[..b.len() / 2]).unwrap();
    let o = ptpdata(&[
        "cache".as_ref(),
        "verify".as_ref(),
        store.as_os_str(),
        "0".as_ref(),
    ]);
    assert_eq!(o.code, 2, "no complete entry to verify: {}", o.stderr);

    let r = cache_json(&["--encoder".as_ref(), ckpt.as_os_str(), store.as_os_str()]);
    assert_eq!(r["outcome"], "built");
    let resumed = r["resumed_frames"].as_u64().unwrap();
    let entry = PathBuf::from(r["dir"].as_str().unwrap());
    let rebuilt = std::fs::read(entry.join("shards").join(shards[0].file_name().unwrap())).unwrap();
    assert_ne!(
        rebuilt, flipped,
        "the damaged staged shard was encoded again"
    );
    assert!(r["encoded_frames"].as_u64().unwrap() > 0, "{r}");
    assert_eq!(
        resumed + r["encoded_frames"].as_u64().unwrap(),
        manifest(&store)["num_frames"].as_u64().unwrap()
    );
    ptpdata(&["cache".as_ref(), "verify".as_ref(), store.as_os_str()]).ok();
    let l = cache_json(&["list".as_ref(), store.as_os_str()]);
    assert_eq!(l.as_array().unwrap().len(), 1);
    assert_eq!(l[0]["status"], "complete");
}

#[test]
fn bad_encoders_fail_with_exit_2_and_write_nothing() {
    let d = tmp();
    let (_, store) = demo_store(d.path(), 2);
    let cache = store.join("cache");
    let run = |args: &[&std::ffi::OsStr]| {
        let mut a: Vec<&std::ffi::OsStr> = vec!["cache".as_ref()];
        a.extend_from_slice(args);
        let o = ptpdata(&a);
        assert_eq!(o.code, 2, "{}", o.stderr);
        assert!(!cache.exists(), "nothing may be written: {}", o.stderr);
        o.stderr
    };
    let missing = d.path().join("missing.pt");
    let e = run(&["--encoder".as_ref(), missing.as_os_str(), store.as_os_str()]);
    assert!(e.contains("missing.pt does not exist"), "{e}");

    let junk = d.path().join("junk.pt");
    std::fs::write(&junk, "definitely not torchscript").unwrap();
    let e = run(&[
        "--encoder".as_ref(),
        junk.as_os_str(),
        store.as_os_str(),
        "--image-keys".as_ref(),
        CAMS[0].as_ref(),
    ]);
    assert!(
        e.contains("junk.pt") && e.contains("not a TorchScript module"),
        "{e}"
    );

    // the spec promises 64 values, the module gives 32
    let ckpt = encoder(d.path(), "enc", Backbone::SmallCnn, 64);
    let e = run(&["--encoder".as_ref(), ckpt.as_os_str(), store.as_os_str()]);
    assert!(
        e.contains("encoder output has shape") && e.contains("64"),
        "{e}"
    );

    // an image feature the store lacks: the store's features are listed
    let e = run(&[
        "--encoder".as_ref(),
        ckpt.as_os_str(),
        store.as_os_str(),
        "--image-keys".as_ref(),
        "obs.frontview_image,obs.robot0_eye_in_hand_image".as_ref(),
        "--crop".as_ref(),
        "76x76".as_ref(),
    ]);
    assert!(
        e.contains("obs.frontview_image") && e.contains("obs.agentview_image uint8 [84, 84, 3]"),
        "{e}"
    );

    // no spec anywhere
    let bare = d.path().join("bare.pt");
    std::fs::copy(&ckpt, &bare).unwrap();
    let e = run(&["--encoder".as_ref(), bare.as_os_str(), store.as_os_str()]);
    assert!(e.contains("no input spec"), "{e}");

    let e = run(&[
        "--encoder".as_ref(),
        ckpt.as_os_str(),
        store.as_os_str(),
        "--device".as_ref(),
        "cuda".as_ref(),
    ]);
    if !tch::Cuda::is_available() {
        assert!(e.contains("not available"), "{e}");
    }
}

#[test]
fn a_failed_build_leaves_no_staging_lock_or_listing() {
    let d = tmp();
    let (_, store) = demo_store(d.path(), 3);
    // the last part is damaged: the probe (episode 0) passes, the build fails on reaching it
    let part = store.join("frames/part-00002.parquet");
    let mut b = std::fs::read(&part).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0x01;
    std::fs::write(&part, b).unwrap();
    let o = ptpdata(&[
        "cache".as_ref(),
        "-q".as_ref(),
        "--encoder".as_ref(),
        "identity".as_ref(),
        store.as_os_str(),
        "--lowdim-keys".as_ref(),
        "obs.robot0_eef_pos".as_ref(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("frames/part-00002.parquet"),
        "{}",
        o.stderr
    );
    let left: Vec<String> = std::fs::read_dir(store.join("cache"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
    let l = cache_json(&["list".as_ref(), store.as_os_str()]);
    assert_eq!(l.as_array().unwrap().len(), 0, "{l}");
}

#[test]
fn sample_reads_the_cache() {
    let d = tmp();
    let (_, store) = demo_store(d.path(), 3);
    let r = cache_json(&[
        "--encoder".as_ref(),
        "identity".as_ref(),
        store.as_os_str(),
        "--lowdim-keys".as_ref(),
        "obs.robot0_eef_pos,obs.robot0_gripper_qpos".as_ref(),
    ]);
    let key = r["key"].as_str().unwrap();
    let with_cache = ptpdata(&[
        "sample".as_ref(),
        store.as_os_str(),
        "--cache".as_ref(),
        key[..6].as_ref(),
        "--n-obs".as_ref(),
        "4".as_ref(),
        "--horizon".as_ref(),
        "8".as_ref(),
        "--all".as_ref(),
        "--contents".as_ref(),
        "--json".as_ref(),
    ])
    .ok();
    let direct = ptpdata(&[
        "sample".as_ref(),
        store.as_os_str(),
        "--obs".as_ref(),
        "obs.robot0_eef_pos,obs.robot0_gripper_qpos".as_ref(),
        "--n-obs".as_ref(),
        "4".as_ref(),
        "--horizon".as_ref(),
        "8".as_ref(),
        "--all".as_ref(),
        "--contents".as_ref(),
        "--json".as_ref(),
    ])
    .ok();
    let a: serde_json::Value = serde_json::from_str(&with_cache.stdout).unwrap();
    let b: serde_json::Value = serde_json::from_str(&direct.stdout).unwrap();
    let wa = a["shown"].as_array().unwrap();
    let wb = b["shown"].as_array().unwrap();
    assert_eq!(wa.len(), wb.len());
    for (x, y) in wa.iter().zip(wb) {
        assert_eq!(x["actions"], y["actions"]);
        // the identity cache is the two features concatenated: one column of 5 per step
        let cat: Vec<f64> = (0..4)
            .flat_map(|t| {
                let p = &y["obs"][0].as_array().unwrap()[t * 3..t * 3 + 3];
                let g = &y["obs"][1].as_array().unwrap()[t * 2..t * 2 + 2];
                p.iter()
                    .chain(g)
                    .map(|v| v.as_f64().unwrap())
                    .collect::<Vec<_>>()
            })
            .collect();
        let got: Vec<f64> = x["obs"][0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(got, cat);
    }
    // a damaged embeddings.bin is refused, not served
    let raw = store.join("cache").join(key).join("embeddings.bin");
    let mut b = std::fs::read(&raw).unwrap();
    b[12] ^= 0x40;
    std::fs::write(&raw, b).unwrap();
    let o = ptpdata(&[
        "sample".as_ref(),
        store.as_os_str(),
        "--cache".as_ref(),
        key[..6].as_ref(),
        "--n-obs".as_ref(),
        "4".as_ref(),
        "--horizon".as_ref(),
        "8".as_ref(),
        "--show".as_ref(),
        "1".as_ref(),
    ]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("embeddings.bin") && o.stderr.contains("blake3"),
        "{}",
        o.stderr
    );
}
