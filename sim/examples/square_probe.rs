//! Runs scripted square-long episodes and prints what happened (a development aid).
use ptpdata_sim::square::{ScriptedPolicy, SquareEnv, CAMERAS};
use ptpdata_sim::Env;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let from: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let verbose = args.get(3).is_some();
    let mut env = SquareEnv::new(if verbose { &CAMERAS[..1] } else { &[] }).expect("scene loads");
    let mut ok = 0;
    for seed in from..from + n {
        env.reset(seed).unwrap();
        let mut pol = ScriptedPolicy::new(&env, seed, 0.03);
        let t0 = std::time::Instant::now();
        let mut frames = Vec::new();
        for t in 0..pol.steps {
            let a = pol.act(&env);
            if verbose {
                let o = env.obs().unwrap();
                if t % 15 == 0 {
                    frames.push(o.images[0].1.clone());
                    let e = env.eef_pos();
                    let nu = env.nut();
                    println!("t {t:3} cmd {:.3} {:.3} {:.3} g {:+.0} eef {:.3} {:.3} {:.3} nut {:.3} {:.3} {:.3} yaw {:.2} fingers {:.3?}", a[0], a[1], a[2], a[9], e[0], e[1], e[2], nu[0], nu[1], nu[2], env.nut_yaw(), env.gripper_qpos());
                }
            }
            env.step(&a).unwrap();
        }
        let s = env.success();
        ok += usize::from(s);
        let nu = env.nut();
        println!("seed {seed}: {} steps {:.2} s, start {:.3?} target {} nut end {:.3} {:.3} {:.3} success {s}", pol.steps, t0.elapsed().as_secs_f64(), env.start, env.target, nu[0], nu[1], nu[2]);
        if verbose {
            ptpdata_sim::eval::write_strip(std::path::Path::new("/tmp/sq_strip.png"), &frames, 84)
                .unwrap();
        }
    }
    println!("{ok}/{n}");
}
