//! `results.md`: the experiment's results in the shape of the paper's Table 1, with the
//! measures beside it (decision points, paired comparisons, closed-loop failures), rendered from
//! `results.json` alone — so that a committed run renders the same today as when it was written
//! (a test renders every run under `bench/runs/`).

use serde_json::Value;

fn pct(v: &Value) -> String {
    v.as_f64()
        .map(|x| format!("{:.0} %", 100.0 * x))
        .unwrap_or_else(|| "–".into())
}

fn ci(v: &Value) -> String {
    match (v[0].as_f64(), v[1].as_f64()) {
        (Some(a), Some(b)) => format!("[{:.0}, {:.0}]", 100.0 * a, 100.0 * b),
        _ => String::new(),
    }
}

fn num(v: &Value, digits: usize) -> String {
    v.as_f64()
        .map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "–".into())
}

/// `results.md`: the table in the shape of the paper's Table 1, and the measures beside it.
pub fn results_md(r: &Value) -> String {
    let mut s = String::new();
    let plan = &r["plan"];
    s += &format!(
        "# {} ({}{} observations{})\n\n",
        r["task"].as_str().unwrap_or(""),
        r["obs"].as_str().unwrap_or(""),
        if plan["past_act"].as_bool() == Some(true) {
            " + past_act"
        } else {
            ""
        },
        if plan["quick"].as_bool() == Some(true) {
            ", --quick"
        } else {
            ""
        }
    );
    s += &format!(
        "Decoder {} layers × width {}, batch {}, {} steps{}; closed loop: {} episodes per row (seeds {}), {} {} steps, {} actions per plan. Held-out demonstrations: seeds {}.\n\n",
        plan["layers"], plan["width"], plan["batch"], plan["steps"],
        // recorded since --obs-norm (2026-12-22); older plans trained with that day's auto
        plan["obs_norm"].as_str().map(|n| format!(", observations normalised {n}")).unwrap_or_default(),
        plan["eval_episodes"],
        r["seeds"]["closed_loop"].as_str().unwrap_or(""), plan["eval_sampler"].as_str().unwrap_or(""),
        plan["denoise_steps"], plan["action_steps"], r["seeds"]["held_out_demonstrations"].as_str().unwrap_or("")
    );
    s += "| policy | history | steps (epochs) | decision accuracy (episodes, 95 % CI) | success, 1 sample (95 % CI) | success, 8 samples (95 % CI) | loss past / future (held out) | train time |\n|---|---|---|---|---|---|---|---|\n";
    for v in r["variants"].as_array().into_iter().flatten() {
        let off = &v["offline"];
        let cl = |k: &str| {
            let e = &v["closed_loop"][k];
            if e.is_null() {
                "–".to_string()
            } else {
                format!(
                    "{} {} ({}/{})",
                    pct(&e["success"]),
                    ci(&e["ci95"]),
                    e["successes"],
                    e["episodes"]
                )
            }
        };
        s += &format!(
            "| {} | {} × {} | {} ({:.1}) | {} ({}/{}, {}) | {} | {} | {} / {} | {:.0} s |\n",
            v["label"].as_str().unwrap_or(""),
            v["n_obs"],
            v["subsample"],
            v["steps"],
            v["epochs"].as_f64().unwrap_or(0.0),
            pct(&off["decision_accuracy"]),
            off["episodes_correct"],
            off["episodes"],
            ci(&off["ci95"]),
            cl("samples_1"),
            cl("samples_8"),
            num(&off["val_loss_past"], 4),
            num(&off["val_loss_future"], 4),
            v["train_seconds"].as_f64().unwrap_or(0.0),
        );
    }
    let d = &r["decision"];
    s += &format!(
        "\nDecision points: {} of {} held-out demonstrations; there the demonstrations' own next actions head for their target {} of the time (the measure's ceiling), and {} alone finds it by 1-NN {} of the time (chance {}).\n",
        d["held_out_episodes_with_a_decision"], d["held_out_episodes"], pct(&d["demonstration_ceiling"]),
        if r["obs"] == "lowdim-object" { "the observation (the robot's state and the object's pose)" } else { "the robot's state" },
        pct(&d["memory_nn_at_decision"]), pct(&d["memory_chance"])
    );
    let p = &r["paired"];
    if ["decision_accuracy", "success", "verification"]
        .iter()
        .any(|k| p[k].as_array().is_some_and(|a| !a.is_empty()))
    {
        s += "\nPaired on the same units (won / lost: where exactly one of the two is right; exact two-sided sign test):\n\n";
    }
    // where no unit differs the comparison says nothing: counted, not listed
    let mut same = 0;
    let mut line = |c: &Value, what: String, units: &str| {
        if c["won"] == 0 && c["lost"] == 0 {
            same += 1;
            return;
        }
        let p = c["sign_test_p"].as_f64().unwrap_or(f64::NAN);
        s += &format!(
            "- {what}: {} won / {} lost of {} {units}, p {}\n",
            c["won"],
            c["lost"],
            c["units"],
            if p < 0.001 {
                "< 0.001".to_string()
            } else {
                format!("= {p:.3}")
            }
        );
    };
    let name = |c: &Value, k: &str| c[k].as_str().unwrap_or("").to_string();
    for c in p["decision_accuracy"].as_array().into_iter().flatten() {
        let what = format!(
            "memory decision, {} vs {}",
            name(c, "row"),
            name(c, "against")
        );
        line(c, what, "held-out episodes");
    }
    for c in p["success"].as_array().into_iter().flatten() {
        let n = c["samples"].as_u64().unwrap_or(1);
        let what = format!(
            "closed-loop success, {} with {n} sample{} vs {} with 1",
            name(c, "row"),
            if n == 1 { "" } else { "s" },
            name(c, "against")
        );
        line(c, what, "seeds");
    }
    for c in p["verification"].as_array().into_iter().flatten() {
        let what = format!("verification, {} with 8 samples vs 1", name(c, "row"));
        line(c, what, "closed-loop seeds");
    }
    if same > 0 {
        s += &format!("- {same} more where no episode differs\n");
    }
    let mut failures = String::new();
    for v in r["variants"].as_array().into_iter().flatten() {
        for k in ["samples_1", "samples_8"] {
            let e = &v["closed_loop"][k];
            if !e.is_null() {
                failures += &format!(
                    "- {} ({}): {}\n",
                    v["label"].as_str().unwrap_or(""),
                    k.replace('_', " "),
                    e["outcomes"]
                );
            }
        }
    }
    if !failures.is_empty() {
        s += "\nFailures (closed loop, per outcome):\n\n";
        s += &failures;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_committed_experiment_renders_to_its_committed_results_md() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../bench/runs");
        let mut found = Vec::new();
        let mut stack = vec![root];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.file_name().is_some_and(|n| n == "results.json") {
                    found.push(p);
                }
            }
        }
        assert!(found.len() >= 10, "{found:?}");
        let mut differ = Vec::new();
        for p in &found {
            let r: Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
            let md = std::fs::read_to_string(p.with_file_name("results.md")).unwrap();
            if results_md(&r) != md {
                differ.push(p.display().to_string());
            }
        }
        assert!(
            differ.is_empty(),
            "{} of {} differ: {differ:#?}",
            differ.len(),
            found.len()
        );
    }
}
