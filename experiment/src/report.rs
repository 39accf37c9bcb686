//! `results.md`: the experiment's results in the shape of the paper's Table 1, with the
//! measures beside it (decision points, paired comparisons, closed-loop failures), rendered from
//! `results.json` alone — so that a committed run renders the same today as when it was written
//! (a test renders every run under `bench/runs/`) — and `results.png`, its chart.

use std::path::Path;

use serde_json::Value;

use crate::plot::{write_png, Canvas, PALETTE};
use crate::Result;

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

/// `results.png` of `ptpdata experiment`: left, decision accuracy and closed-loop success (1 and
/// 8 samples) per policy with their 95 % intervals; right, the held-out validation loss of each
/// run against its training wall time (from the runs' `metrics.csv`).
pub fn results_plot(r: &serde_json::Value, out: &Path) -> Result<()> {
    let (w, h) = (1000usize, 440usize);
    let mut c = Canvas::new(w, h);
    let ink = [40, 40, 40];
    let grey = [225, 225, 225];
    let rows: Vec<&serde_json::Value> = r["variants"].as_array().into_iter().flatten().collect();
    // left panel
    let (x0, x1, y0, y1) = (50.0, 560.0, 40.0, 380.0);
    let y = |v: f64| y1 - v.clamp(0.0, 1.0) * (y1 - y0);
    for k in 0..=4 {
        let v = k as f64 / 4.0;
        c.line((x0, y(v)), (x1, y(v)), grey);
        c.text(8, y(v) as i64 - 5, &format!("{:.0}%", 100.0 * v), ink);
    }
    c.line((x0, y0), (x0, y1), ink);
    c.line((x0, y1), (x1, y1), ink);
    let measures: [(&str, [u8; 3]); 3] = [
        ("decision acc", PALETTE[1]),
        ("success 1 sample", PALETTE[0]),
        ("success 8 samples", PALETTE[2]),
    ];
    let group = (x1 - x0) / rows.len().max(1) as f64;
    let bw = group / 4.5;
    for (i, row) in rows.iter().enumerate() {
        let gx = x0 + i as f64 * group + group * 0.12;
        let vals = [
            (
                &row["offline"]["decision_accuracy"],
                &row["offline"]["ci95"],
            ),
            (
                &row["closed_loop"]["samples_1"]["success"],
                &row["closed_loop"]["samples_1"]["ci95"],
            ),
            (
                &row["closed_loop"]["samples_8"]["success"],
                &row["closed_loop"]["samples_8"]["ci95"],
            ),
        ];
        for (m, (v, ci)) in vals.iter().enumerate() {
            let Some(v) = v.as_f64() else { continue };
            let bx = gx + m as f64 * bw;
            c.rect(bx, y(v), bx + bw - 3.0, y1, measures[m].1);
            if let (Some(lo), Some(hi)) = (ci[0].as_f64(), ci[1].as_f64()) {
                let cx = bx + bw / 2.0 - 1.5;
                c.line((cx, y(lo)), (cx, y(hi)), ink);
                c.line((cx - 4.0, y(lo)), (cx + 4.0, y(lo)), ink);
                c.line((cx - 4.0, y(hi)), (cx + 4.0, y(hi)), ink);
            }
        }
        let name = row["name"].as_str().unwrap_or("");
        // every other name a line lower, so that long neighbours do not overlap
        c.text(
            gx as i64,
            (y1 + 10.0) as i64 + (i % 2) as i64 * 14,
            name,
            ink,
        );
    }
    for (m, (label, col)) in measures.iter().enumerate() {
        let lx = 60 + m as i64 * 170;
        c.rect(lx as f64, 12.0, lx as f64 + 10.0, 22.0, *col);
        c.text(lx + 14, 12, label, ink);
    }
    // right panel: validation loss against wall time
    let (px0, px1) = (640.0, 980.0);
    let mut curves = Vec::new();
    for row in &rows {
        if row["name"]
            .as_str()
            .is_some_and(|n| n.ends_with("quarter") || n.ends_with("-best"))
        {
            // kept copies of h16-ptp's run: the same curve
            continue;
        }
        let Some(ck) = row["checkpoint"].as_str() else {
            continue;
        };
        let metrics = Path::new(ck).parent().map(|p| p.join("metrics.csv"));
        let Some(text) = metrics.and_then(|m| std::fs::read_to_string(m).ok()) else {
            continue;
        };
        // cached image variants start after stage 1 and the cache
        let t0 = row["time_offset_seconds"].as_f64().unwrap_or(0.0);
        let mut pts = Vec::new();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let step = f.first().and_then(|s| s.parse::<f64>().ok());
            let val = f.get(4).and_then(|s| s.parse::<f64>().ok());
            let sps = f.get(5).and_then(|s| s.parse::<f64>().ok());
            if let (Some(st), Some(v), Some(sps)) = (step, val, sps) {
                if v > 0.0 && sps > 0.0 {
                    pts.push((t0 + st / sps, v.log10()));
                }
            }
        }
        curves.push((row["name"].as_str().unwrap_or("").to_string(), pts));
    }
    let tmax = curves
        .iter()
        .flat_map(|c| c.1.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let ls: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.1.iter().map(|p| p.1))
        .collect();
    let (lo, hi) = ls
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if ls.is_empty() {
        (-2.0, 0.0)
    } else {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    };
    let xy = |t: f64, v: f64| {
        (
            px0 + t / tmax * (px1 - px0),
            y0 + (hi - v) / (hi - lo) * (y1 - y0),
        )
    };
    let mut e = lo;
    while e <= hi + 1e-9 {
        let yy = y0 + (hi - e) / (hi - lo) * (y1 - y0);
        c.line((px0, yy), (px1, yy), grey);
        c.text(
            px0 as i64 - 40,
            yy as i64 - 5,
            &format!("1e{}", e as i64),
            ink,
        );
        e += 1.0;
    }
    c.line((px0, y0), (px0, y1), ink);
    c.line((px0, y1), (px1, y1), ink);
    for k in 0..=4 {
        let t = tmax * k as f64 / 4.0;
        c.text(
            xy(t, lo).0 as i64 - 8,
            (y1 + 10.0) as i64,
            &format!("{}", t.round() as u64),
            ink,
        );
    }
    c.text(
        px0 as i64 + 60,
        (y1 + 30.0) as i64,
        "train wall time (s)",
        ink,
    );
    c.text(px0 as i64, 12, "val loss", ink);
    for (i, (name, pts)) in curves.iter().enumerate() {
        let col = PALETTE[(i + 3) % PALETTE.len()];
        for p in pts.windows(2) {
            c.line(xy(p[0].0, p[0].1), xy(p[1].0, p[1].1), col);
        }
        if let [p] = pts.as_slice() {
            // a run validated once (the end-to-end baseline stopped by its time limit early)
            let (x, y) = xy(p.0, p.1);
            c.rect(x - 3.0, y - 3.0, x + 3.0, y + 3.0, col);
        }
        // three names a row, so that four or more runs stay on the canvas
        let (lx, ly) = (
            px0 as i64 + 90 + (i % 3) as i64 * 90,
            12 + (i / 3) as i64 * 14,
        );
        c.text(lx, ly, name, col);
    }
    write_png(out, &c)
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
