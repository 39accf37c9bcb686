//! The aloha-return scene in MuJoCo: it loads, renders, the scripted policy does the task, and
//! episodes are a function of their seed.

mod common;

use ptpdata_sim::aloha::{AlohaEnv, ScriptedPolicy, IMAGE};
use ptpdata_sim::Env;

#[test]
fn scene_loads_and_renders_non_blank_images() {
    let mut env = AlohaEnv::new(&["top", "right_wrist"]).expect("scene loads");
    env.reset(0).unwrap();
    for _ in 0..3 {
        let a: Vec<f32> = env.arm_q().iter().map(|&q| q as f32).chain([1.0]).collect();
        env.step(&a).unwrap();
    }
    let obs = env.obs().unwrap();
    assert_eq!(obs.lowdim[0].0, "observation.state");
    assert_eq!(obs.lowdim[0].1.len(), 7);
    // the cube's pose: still where it started, upright
    assert_eq!(obs.lowdim[1].0, "observation.object");
    let o = &obs.lowdim[1].1;
    let cube = env.cube();
    for i in 0..3 {
        assert!((o[i] as f64 - cube[i]).abs() < 1e-5, "{o:?} vs {cube:?}");
        assert!(
            (o[i] as f64 - env.start[i]).abs() < 0.01,
            "{o:?} vs {:?}",
            env.start
        );
    }
    assert!((o[6] - 1.0).abs() < 1e-3, "upright, xyzw: {o:?}");
    assert_eq!(obs.images.len(), 2);
    for (name, px) in &obs.images {
        common::assert_rendered(name, px, IMAGE);
    }
    // The two cameras see different things.
    assert_ne!(obs.images[0].1, obs.images[1].1);
    assert!(env.step(&[0.0; 3]).is_err(), "a 3-d action is refused");
}

#[test]
fn scripted_episode_succeeds_and_is_a_function_of_its_seed() {
    let run = |seed: u64| {
        let mut env = AlohaEnv::new(&[]).unwrap();
        env.reset(seed).unwrap();
        let mut pol = ScriptedPolicy::new(&env, seed, 0.03);
        let d0 = dist(env.pinch(), env.start);
        let mut d60 = 0.0;
        let mut lifted = 0.0f64;
        for t in 0..env.max_steps() {
            let a = pol.act(&mut env, t);
            env.step(&a).unwrap();
            if t == 90 {
                d60 = dist(env.pinch(), [env.start[0], env.start[1], 0.14]);
            }
            lifted = lifted.max(env.cube()[2]);
        }
        (
            env.success(),
            env.cube(),
            d0,
            d60,
            lifted,
            env.start,
            env.target,
        )
    };
    let (ok, end, d0, d_above, lifted, start, target) = run(0);
    assert!(
        d_above < 0.03 && d0 > 0.2,
        "the gripper reaches the cube: {d0:.3} → {d_above:.3}"
    );
    assert!(lifted > 0.15, "the cube is lifted: {lifted:.3}");
    assert!(
        ok,
        "scripted episode 0 fails: cube {end:?}, start {start:?}, target {target:?}"
    );
    // the target is the spot nearer the start
    let near = if start[1] < 0.5 { 0.4 } else { 0.6 };
    assert_eq!(target[1], near);
    let again = run(0);
    assert_eq!(again.1, end, "same seed, same episode");
    assert_ne!(run(1).5, start, "another seed, another cube position");
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn per_step_noise_is_fresh_at_every_step_per_waypoint_noise_is_not() {
    use ptpdata_sim::{NoiseMode, SceneOptions};
    let targets = |mode: NoiseMode| {
        let mut env = AlohaEnv::new(&[]).unwrap();
        env.set_scene(SceneOptions {
            noise: mode,
            ..SceneOptions::default()
        });
        env.reset(3).unwrap();
        let mut pol = ScriptedPolicy::new(&env, 3, 0.03);
        let mut out = Vec::new();
        for t in 0..175 {
            let a = pol.act(&mut env, t);
            env.step(&a).unwrap();
            out.push(pol.last_target);
        }
        (out, env.start)
    };
    // t 130..170 holds one waypoint (the grasp): constant per waypoint, fresh ±3 cm per step
    let (w, start) = targets(NoiseMode::PerWaypoint);
    let (s, _) = targets(NoiseMode::PerStep);
    assert!(w[131..170].windows(2).all(|p| p[0] == p[1]));
    let moves = s[131..170].windows(2).filter(|p| p[0] != p[1]).count();
    assert_eq!(moves, 38, "per-step noise changes the target every step");
    for p in &s[131..170] {
        // the waypoint itself carries no noise: the grasp point, ±3 cm on each axis
        assert!((p[0] - start[0]).abs() <= 0.03 + 1e-9 && (p[1] - start[1]).abs() <= 0.03 + 1e-9);
        assert!((p[2] - 0.015).abs() <= 0.03 + 1e-9);
    }
    assert_eq!(
        SceneOptions::default().noise,
        NoiseMode::PerWaypoint,
        "see NoiseMode's note"
    );
}
