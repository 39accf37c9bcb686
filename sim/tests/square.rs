//! The square-long scene in MuJoCo: robosuite's models compose and render, the scripted policy
//! puts the nut on the farther peg, episodes are a function of their seed, and halfway through
//! the robot is where it would be for either target.

mod common;

use ptpdata_sim::square::{ScriptedPolicy, SquareEnv, ACTION_DIM, CAMERAS, IMAGE, PEGS};
use ptpdata_sim::Env;

#[test]
fn scene_loads_and_renders_non_blank_images() {
    let mut env = SquareEnv::new(&CAMERAS).expect("scene loads");
    env.reset(0).unwrap();
    let p = env.eef_pos();
    let hold: Vec<f32> = p
        .iter()
        .chain(&ptpdata_sim::square::rot6(&env.down))
        .map(|&v| v as f32)
        .chain([-1.0])
        .collect();
    assert_eq!(hold.len(), ACTION_DIM);
    for _ in 0..3 {
        env.step(&hold).unwrap();
    }
    let moved = env.eef_pos();
    assert!(
        (0..3).all(|i| (moved[i] - p[i]).abs() < 0.01),
        "holding the pose keeps the gripper still: {p:?} → {moved:?}"
    );
    let obs = env.obs().unwrap();
    let names: Vec<(&str, usize)> = obs
        .lowdim
        .iter()
        .map(|(n, v)| (n.as_str(), v.len()))
        .collect();
    assert_eq!(
        names,
        [
            ("observation.eef_pos", 3),
            ("observation.eef_quat", 4),
            ("observation.gripper_qpos", 2),
            ("observation.object", 7),
            ("observation.past_act", ACTION_DIM)
        ]
    );
    let q = &obs.lowdim[1].1;
    let norm: f32 = q.iter().map(|v| v * v).sum();
    assert!((norm - 1.0).abs() < 1e-4, "unit quaternion: {q:?}");
    // the object pose is the nut's: where it started (it has not been touched), unit quaternion
    // whose yaw is the nut's
    let o = &obs.lowdim[3].1;
    let nut = env.nut();
    for i in 0..3 {
        assert!((o[i] as f64 - nut[i]).abs() < 1e-5, "{o:?} vs {nut:?}");
        assert!(
            (o[i] as f64 - env.start[i]).abs() < 0.01,
            "{o:?} vs start {:?}",
            env.start
        );
    }
    let norm: f32 = o[3..].iter().map(|v| v * v).sum();
    assert!((norm - 1.0).abs() < 1e-4, "unit quaternion: {o:?}");
    let (x, y, z, w) = (o[3] as f64, o[4] as f64, o[5] as f64, o[6] as f64);
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    assert!(
        (yaw - env.nut_yaw()).abs() < 1e-4,
        "{yaw} vs {}",
        env.nut_yaw()
    );
    assert_eq!(obs.images.len(), 2);
    for (name, px) in &obs.images {
        common::assert_rendered(name, px, IMAGE);
    }
    assert_ne!(obs.images[0].1, obs.images[1].1);
    assert!(env.step(&[0.0; 7]).is_err(), "a 7-d action is refused");
}

struct Run {
    success: bool,
    start: [f64; 3],
    target: usize,
    end: [f64; 3],
    lifted: f64,
    mid_eef: [f64; 3],
    steps: usize,
}

fn run(seed: u64) -> Run {
    let mut env = SquareEnv::new(&[]).unwrap();
    env.reset(seed).unwrap();
    let mut pol = ScriptedPolicy::new(&env, seed, 0.03);
    let mut lifted = 0.0f64;
    let mut mid_eef = [0.0; 3];
    for t in 0..pol.steps {
        let a = pol.act(&env);
        env.step(&a).unwrap();
        lifted = lifted.max(env.nut()[2]);
        if t == pol.steps / 2 {
            mid_eef = env.eef_pos();
        }
    }
    Run {
        success: env.success(),
        start: env.start,
        target: env.target,
        end: env.nut(),
        lifted,
        mid_eef,
        steps: pol.steps,
    }
}

#[test]
fn scripted_episodes_put_the_nut_on_the_farther_peg() {
    let mut targets = [0; 2];
    for seed in 0..6 {
        let r = run(seed);
        let far = |k: usize| (r.start[0] - PEGS[k][0]).hypot(r.start[1] - PEGS[k][1]);
        assert!(
            far(r.target) >= far(1 - r.target),
            "target is the farther peg"
        );
        assert!(
            r.lifted > 0.95,
            "seed {seed}: the nut is lifted: {:.3}",
            r.lifted
        );
        assert!(
            r.success,
            "seed {seed}: nut ends at {:?} (start {:?}, target {:?})",
            r.end, r.start, PEGS[r.target]
        );
        // Halfway, the gripper circles over the middle of the table, for either target.
        assert!(
            r.mid_eef[0].abs() < 0.2 && r.mid_eef[1].abs() < 0.12 && r.mid_eef[2] > 0.95,
            "seed {seed}: halfway at {:?}",
            r.mid_eef
        );
        assert!((200..320).contains(&r.steps), "{}", r.steps);
        targets[r.target] += 1;
    }
    assert!(
        targets[0] > 0 && targets[1] > 0,
        "both pegs are targets: {targets:?}"
    );
    let (a, b) = (run(3), run(3));
    assert_eq!(a.end, b.end, "same seed, same episode");
    assert_ne!(run(4).start, a.start, "another seed, another nut position");
}

#[test]
fn the_nut_starts_as_in_ldps_runner_unless_asked_for_a_random_yaw() {
    use ptpdata_sim::{NutYaw, SceneOptions};
    let mut env = SquareEnv::new(&[]).unwrap();
    let mut starts = Vec::new();
    for seed in 0..4 {
        env.reset(seed).unwrap();
        // robosuite's quaternion (w, x, y, z) = (-0.98421243, 0, 0, 0.17699121): yaw -0.3559
        assert!(
            (env.nut_yaw() - ptpdata_sim::square::LDP_NUT_YAW).abs() < 1e-6,
            "seed {seed}: yaw {}",
            env.nut_yaw()
        );
        assert!(
            (ptpdata_sim::square::LDP_NUT_YAW - 2.0 * 0.17699121f64.atan2(-0.98421243)
                + std::f64::consts::TAU)
                .abs()
                < 1e-5
        );
        starts.push(env.start);
    }
    env.set_scene(SceneOptions {
        nut_yaw: NutYaw::Random,
        ..SceneOptions::default()
    });
    let yaws: Vec<f64> = (0..4)
        .map(|seed| {
            env.reset(seed).unwrap();
            assert_eq!(
                env.start, starts[seed as usize],
                "x, y of a seed do not depend on the yaw mode"
            );
            env.nut_yaw()
        })
        .collect();
    assert!(
        yaws.windows(2).all(|w| (w[0] - w[1]).abs() > 1e-3),
        "random yaws {yaws:?}"
    );
}

/// The gripper is driven as robosuite's `PandaGripper` drives it (issue 28): only the command's
/// sign counts, so a small positive command closes the fingers fully and a small negative one
/// opens them fully — with the old linear mapping, +0.3 left them 35 % open.
#[test]
fn gripper_commands_act_by_their_sign_as_robosuite_has_it() {
    let mut env = SquareEnv::new(&[]).expect("scene loads");
    env.reset(3).unwrap();
    let p = env.eef_pos();
    let rot = ptpdata_sim::square::rot6(&env.down);
    let hold =
        |g: f32| -> Vec<f32> { p.iter().chain(&rot).map(|&v| v as f32).chain([g]).collect() };
    let open = env.gripper_qpos();
    assert!(open[0] > 0.039 && open[1] < -0.039, "starts open: {open:?}");
    // One control step (50 × 2 ms) moves the state by 0.5 of its 2: the fingers are on their
    // way, not there.
    env.step(&hold(0.3)).unwrap();
    let mid = env.gripper_qpos();
    assert!(mid[0] > 0.005, "not closed after one step: {mid:?}");
    for _ in 0..9 {
        env.step(&hold(0.3)).unwrap();
    }
    let closed = env.gripper_qpos();
    assert!(
        closed[0].abs() < 0.002 && closed[1].abs() < 0.002,
        "+0.3 closes fully: {closed:?}"
    );
    for _ in 0..10 {
        env.step(&hold(-0.3)).unwrap();
    }
    let reopened = env.gripper_qpos();
    assert!(
        reopened[0] > 0.038 && reopened[1] < -0.038,
        "-0.3 opens fully: {reopened:?}"
    );
    // 0 holds the state where it is: one step of +1 from open (state −0.5, fingers at 0.03),
    // then 0 for five steps.
    env.step(&hold(1.0)).unwrap();
    for _ in 0..5 {
        env.step(&hold(0.0)).unwrap();
    }
    let held = env.gripper_qpos();
    assert!(
        held[0] > 0.025 && held[0] < 0.035,
        "0 holds a partly closed gripper at 0.03: {held:?}"
    );
}

#[test]
fn each_frame_carries_the_action_executed_before_it_as_past_act() {
    use ptpdata_sim::collect::{collect, CollectOptions};
    use ptpdata_sim::PAST_ACT_KEY;
    let past = |env: &mut SquareEnv| -> Vec<f32> {
        let o = env.obs().unwrap();
        o.lowdim
            .into_iter()
            .find(|(n, _)| n == PAST_ACT_KEY)
            .expect("square-long observes past_act")
            .1
    };
    let mut env = SquareEnv::new(&[]).expect("scene loads");
    env.reset(5).unwrap();
    assert_eq!(
        past(&mut env),
        vec![0.0; ACTION_DIM],
        "zeros at the first frame"
    );
    let p = env.eef_pos();
    let a: Vec<f32> = p
        .iter()
        .chain(&ptpdata_sim::square::rot6(&env.down))
        .map(|&v| v as f32)
        .chain([0.25])
        .collect();
    env.step(&a).unwrap();
    assert_eq!(past(&mut env), a);
    env.reset(6).unwrap();
    assert_eq!(past(&mut env), vec![0.0; ACTION_DIM], "a reset forgets it");

    // in a collected store: the action column shifted down by one frame, zeros first
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("store");
    let opts = CollectOptions {
        episodes: 1,
        seed: 11,
        noise: 0.0,
        workers: 1,
        only_success: false,
        cameras: vec![],
        mode: ptpdata_schemas::writer::WriteMode::CreateNew,
        scene: Default::default(),
    };
    collect::<SquareEnv>(&out, &opts, &|_, _| {}).unwrap();
    let s = ptpdata_schemas::Store::open(&out).unwrap();
    let (pi, f) = s.feature(PAST_ACT_KEY).unwrap();
    assert!(
        !f.observed_by_default(),
        "no default observation takes past actions unasked"
    );
    let (ai, _) = s.feature("action").unwrap();
    let v = s.read_episode_values(0, &[pi, ai]).unwrap();
    let (
        ptpdata_schemas::values::Values::Float32(past),
        ptpdata_schemas::values::Values::Float32(act),
    ) = (&v[0], &v[1])
    else {
        panic!("float32 columns");
    };
    let n = act.len() / ACTION_DIM;
    assert!(n > 100 && past.len() == act.len());
    assert!(past[..ACTION_DIM].iter().all(|&x| x == 0.0));
    assert_eq!(&past[ACTION_DIM..], &act[..(n - 1) * ACTION_DIM]);
}
