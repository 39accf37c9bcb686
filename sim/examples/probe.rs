//! Runs one scripted aloha-return episode and prints what happened (a development aid).
use ptpdata_sim::aloha::{AlohaEnv, ScriptedPolicy};
use ptpdata_sim::Env;

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let mut env = AlohaEnv::new(&["top"]).expect("scene loads");
    env.reset(seed).unwrap();
    let mut pol = ScriptedPolicy::new(&env, seed, 0.03);
    let t0 = std::time::Instant::now();
    for t in 0..env.max_steps() {
        let a = pol.act(&mut env, t);
        env.step(&a).unwrap();
        let _ = env.obs().unwrap();
        if t % 50 == 0 || t == 499 {
            let c = env.cube();
            let p = env.pinch();
            let g = pol.last_target;
            let q: Vec<f64> = a[..6].iter().map(|&x| x as f64).collect();
            let f = env.fk(&q);
            println!(
                "   ik fk {:.3} {:.3} {:.3}  q {:?}  actual {:?}",
                f[0],
                f[1],
                f[2],
                &q,
                env.arm_q()
            );
            println!("t {t:3} cube {:.3} {:.3} {:.3} grip {:.2} pinch {:.3} {:.3} {:.3} target {:.3} {:.3} {:.3}", c[0], c[1], c[2], env.gripper(), p[0], p[1], p[2], g[0], g[1], g[2]);
        }
    }
    println!(
        "start {:?} target {:?} success {} in {:.2} s",
        env.start,
        env.target,
        env.success(),
        t0.elapsed().as_secs_f64()
    );
}
