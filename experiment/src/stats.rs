//! The statistics of the comparison: the exact sign test, and the paired comparisons that say
//! whether the *same* episodes move between two policies (what two overlapping intervals
//! cannot) — the memory decision on held-out demonstrations, closed-loop success on shared seeds,
//! and verification (8 samples against 1). Wilson intervals live with the evaluation
//! (`ptpdata_sim::eval::wilson`), which reports them per run.

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::{Error, Result};

/// Exact two-sided sign test: the probability, were winning and losing equally likely, of a
/// split at least as uneven as `won` : `lost` (ties — episodes both got right or both wrong —
/// carry no information and are left out).
pub fn sign_test(won: usize, lost: usize) -> f64 {
    let n = won + lost;
    if n == 0 {
        return 1.0;
    }
    // ln C(n, i) - n ln 2, summed over the tail i >= max(won, lost)
    let ln_choose = |i: usize| -> f64 {
        (0..i)
            .map(|j| ((n - j) as f64).ln() - ((j + 1) as f64).ln())
            .sum()
    };
    let tail: f64 = (won.max(lost)..=n)
        .map(|i| (ln_choose(i) - n as f64 * std::f64::consts::LN_2).exp())
        .sum();
    (2.0 * tail).min(1.0)
}

/// `a` against `b` on the same units (held-out episodes, closed-loop seeds): where exactly one
/// of them is right, how often it is `a`.
pub fn paired(a: &BTreeMap<u64, bool>, b: &BTreeMap<u64, bool>) -> Value {
    let (mut won, mut lost, mut n) = (0, 0, 0);
    for (k, &x) in a {
        if let Some(&y) = b.get(k) {
            n += 1;
            won += usize::from(x && !y);
            lost += usize::from(!x && y);
        }
    }
    json!({ "units": n, "won": won, "lost": lost, "sign_test_p": sign_test(won, lost) })
}

/// Per held-out episode: do the row's draws mostly head for the target?
pub fn offline_units(row: &Value) -> Option<BTreeMap<u64, bool>> {
    let eps = row["offline"]["per_episode"].as_array()?;
    eps.iter()
        .map(|e| {
            let (k, n) = (e["draws_correct"].as_u64()?, e["draws"].as_u64()?);
            Some((e["episode"].as_u64()?, 2 * k > n))
        })
        .collect()
}

/// Per closed-loop seed: did the episode succeed?
pub fn closed_loop_units(row: &Value, samples: &str) -> Result<Option<BTreeMap<u64, bool>>> {
    let Some(p) = row["closed_loop"][samples]["episodes_jsonl"].as_str() else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(p).map_err(|source| Error::Read {
        path: p.into(),
        source,
    })?;
    let mut m = BTreeMap::new();
    for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        let bad = |what: String| Error::Episode {
            path: p.into(),
            line: i + 1,
            what,
        };
        let e: Value = serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
        let (Some(seed), Some(ok)) = (e["seed"].as_u64(), e["success"].as_bool()) else {
            return Err(bad("expected \"seed\" and \"success\"".into()));
        };
        m.insert(seed, ok);
    }
    Ok(Some(m))
}

/// The paired comparisons behind "above h2" and "verification helps": each row's memory
/// decision against h2's (and a PTP row's against h16 no-PTP's) on the same held-out episodes,
/// each row's closed-loop success (1 and 8 samples) against h2's and a PTP row's also against
/// no-PTP's single sample, and each row's 8 verified samples against its 1 sample, on the same
/// closed-loop seeds. A paired test sees what two overlapping intervals cannot: whether the same episodes move.
pub fn paired_comparisons(rows: &[Value]) -> Result<Value> {
    // each row's units, read once: offline episodes, closed-loop seeds with 1 and 8 samples
    struct Units<'a> {
        name: &'a str,
        ptp: bool,
        offline: Option<BTreeMap<u64, bool>>,
        s1: Option<BTreeMap<u64, bool>>,
        s8: Option<BTreeMap<u64, bool>>,
    }
    let all = rows
        .iter()
        .map(|r| {
            Ok(Units {
                name: r["name"].as_str().unwrap_or(""),
                ptp: r["ptp"] != "none",
                offline: offline_units(r),
                s1: closed_loop_units(r, "samples_1")?,
                s8: closed_loop_units(r, "samples_8")?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let find = |name: &str| all.iter().find(|u| u.name == name);
    let compare = |a: &BTreeMap<u64, bool>, b: &BTreeMap<u64, bool>, fields: Value| {
        let mut c = paired(a, b);
        for (k, v) in fields.as_object().into_iter().flatten() {
            c[k] = v.clone();
        }
        c
    };
    let (mut decision, mut success, mut verification) = (Vec::new(), Vec::new(), Vec::new());
    for u in &all {
        // h2, and for a PTP row also no-PTP; never a row against itself
        let against = ["h2", "h16-noptp"]
            .into_iter()
            .filter(|o| *o != u.name && (*o == "h2" || u.ptp))
            .filter_map(find);
        for o in against {
            if let (Some(a), Some(b)) = (&u.offline, &o.offline) {
                decision.push(compare(a, b, json!({"row": u.name, "against": o.name})));
            }
            for (samples, a) in [(1, &u.s1), (8, &u.s8)] {
                if let (Some(a), Some(b)) = (a, &o.s1) {
                    let f = json!({"row": u.name, "samples": samples, "against": o.name});
                    success.push(compare(a, b, f));
                }
            }
        }
        if let (Some(s8), Some(s1)) = (&u.s8, &u.s1) {
            verification.push(compare(s8, s1, json!({"row": u.name})));
        }
    }
    Ok(json!({
        "decision_accuracy": decision,
        "verification": verification,
        "success": success,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paired_comparisons_count_the_units_where_exactly_one_is_right() {
        // exact values: 5 : 0 -> 2 / 32; 16 : 10 -> 0.327; 3 : 3 -> 1; nothing -> 1
        assert!((sign_test(5, 0) - 0.0625).abs() < 1e-12);
        assert!((sign_test(0, 5) - 0.0625).abs() < 1e-12);
        assert!((sign_test(16, 10) - 0.32694).abs() < 1e-4);
        assert_eq!(sign_test(3, 3), 1.0);
        assert_eq!(sign_test(0, 0), 1.0);
        let ep = |k: &[(u64, u64)]| {
            Value::Array(
                k.iter()
                    .map(|(e, c)| json!({"episode": e, "draws_correct": c, "draws": 8}))
                    .collect(),
            )
        };
        let d = tempfile::tempdir().unwrap();
        let s1 = d.path().join("s1.jsonl");
        let s8 = d.path().join("s8.jsonl");
        std::fs::write(&s1, "{\"seed\":7,\"success\":false}\n{\"seed\":8,\"success\":true}\n{\"seed\":9,\"success\":false}\n").unwrap();
        std::fs::write(&s8, "{\"seed\":7,\"success\":true}\n{\"seed\":8,\"success\":true}\n{\"seed\":9,\"success\":true}\n").unwrap();
        let h2 = d.path().join("h2.jsonl");
        std::fs::write(&h2, "{\"seed\":7,\"success\":false}\n{\"seed\":8,\"success\":false}\n{\"seed\":9,\"success\":true}\n").unwrap();
        let rows = vec![
            json!({"name": "h2", "ptp": "none", "offline": {"per_episode": ep(&[(0, 0), (1, 8), (2, 3), (3, 4)])},
                   "closed_loop": {"samples_1": {"episodes_jsonl": h2}}}),
            json!({"name": "h16-noptp", "ptp": "none", "offline": {"per_episode": ep(&[(0, 0), (1, 0), (2, 3), (3, 8)])}}),
            json!({"name": "h16-ptp", "ptp": "full",
                   "offline": {"per_episode": ep(&[(0, 5), (1, 8), (2, 7), (3, 0)])},
                   "closed_loop": {"samples_1": {"episodes_jsonl": s1}, "samples_8": {"episodes_jsonl": s8}}}),
        ];
        let p = paired_comparisons(&rows).unwrap();
        let d = p["decision_accuracy"].as_array().unwrap();
        // h16-noptp vs h2: ep 1 lost, ep 3 won (4 of 8 is not a majority: h2 wrong there)
        assert_eq!(
            (&d[0]["row"], &d[0]["against"], &d[0]["won"], &d[0]["lost"]),
            (&json!("h16-noptp"), &json!("h2"), &json!(1), &json!(1))
        );
        // PTP vs h2: eps 0 and 2 won; vs no-PTP: 0, 1, 2 won, 3 lost
        assert_eq!(
            (&d[1]["won"], &d[1]["lost"], &d[1]["units"]),
            (&json!(2), &json!(0), &json!(4))
        );
        assert_eq!(
            (&d[2]["against"], &d[2]["won"], &d[2]["lost"]),
            (&json!("h16-noptp"), &json!(3), &json!(1))
        );
        assert_eq!(d.len(), 3, "h2 is not compared with itself");
        let v = &p["verification"][0];
        assert_eq!(
            (&v["row"], &v["won"], &v["lost"], &v["units"]),
            (&json!("h16-ptp"), &json!(2), &json!(0), &json!(3))
        );
        assert!((v["sign_test_p"].as_f64().unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(p["verification"].as_array().unwrap().len(), 1);
        // success against h2's single sample (no-PTP has no closed loop here): PTP's 1 sample
        // wins seed 8 and loses seed 9, its 8 samples win seeds 7 and 8
        let s = p["success"].as_array().unwrap();
        assert_eq!(s.len(), 2, "{s:?}");
        assert_eq!(
            (&s[0]["row"], &s[0]["samples"], &s[0]["against"]),
            (&json!("h16-ptp"), &json!(1), &json!("h2"))
        );
        assert_eq!((&s[0]["won"], &s[0]["lost"]), (&json!(1), &json!(1)));
        assert_eq!(
            (&s[1]["samples"], &s[1]["won"], &s[1]["lost"]),
            (&json!(8), &json!(2), &json!(0))
        );
        // a broken episodes.jsonl is named, not skipped
        std::fs::write(&s8, "{\"seed\":7}\n").unwrap();
        let e = paired_comparisons(&rows).unwrap_err().to_string();
        assert!(e.contains("s8.jsonl") && e.contains("success"), "{e}");
    }
}
