//! ALOHA pick-centre-return (REFERENCE §4): the right ViperX arm of the bimanual ALOHA picks a
//! cube, carries it to a meeting point in the centre of view and wiggles it there, then puts it
//! back on the start spot nearer to where the cube began — which the state at the meeting point
//! no longer tells, so a policy has to remember.
//!
//! Scene: gym-aloha's joint-position-actuated bimanual model (`scene.xml`, the two `vx300s_*`
//! arms, their meshes), composed here with a 4 cm cube; physics at 2 ms, control at 50 Hz (10
//! substeps), 500 control steps. Cameras `top` and `right_wrist` at 84×84. Observations: the
//! right arm's 6 joint angles plus the gripper opening in [0, 1] (`observation.state`, 7-d) and
//! the cube's pose (`observation.object`, position 3 + quaternion xyzw 4); actions: 6 joint targets plus the gripper command in [0, 1] (7-d).
//!
//! The scripted policy solves IK (damped least squares on the gripper's pinch site, gripper
//! pointing down) for noisy waypoints: approach and grasp (t 0–170), lift, carry to the meeting
//! point and wiggle (t 200–270), go to the start spot nearer the cube's initial position — one of
//! two modes, (0.1, 0.4) or (0.1, 0.6) — and release (t 320–420), lift away. Success: the cube
//! was lifted more than 15 cm away from its start, and ends on the table within 5 cm of its
//! target spot.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::ik::{from_axes, Mat3, SiteIk};
use crate::scene::Cameras;
use crate::{assets_dir, Env, Error, Obs, Result};

const TASK: &str = "aloha-return";
/// Control steps per episode.
pub const STEPS: usize = 500;
/// Physics substeps per control step (2 ms physics, 50 Hz control).
pub const SUBSTEPS: usize = 10;
/// Control rate.
pub const FPS: f64 = 50.0;
/// Image side.
pub const IMAGE: usize = 84;
/// The two return spots (xy).
pub const SPOTS: [[f64; 2]; 2] = [[0.1, 0.4], [0.1, 0.6]];
/// The meeting point in the centre of view.
pub const MEET: [f64; 3] = [0.0, 0.5, 0.25];
const JOINTS: [&str; 6] = [
    "waist",
    "shoulder",
    "elbow",
    "forearm_roll",
    "wrist_angle",
    "wrist_rotate",
];
const FINGER_OPEN: f64 = 0.057;
const FINGER_CLOSED: f64 = 0.021;
const CUBE_HALF: f64 = 0.02;
/// Largest change of a joint target per control step (rad), ~2.5 rad/s.
const MAX_JOINT_STEP: f64 = 0.05;

/// The composed MJCF (includes gym-aloha's files by absolute path).
pub fn scene_xml() -> Result<String> {
    let dir = assets_dir().join("aloha");
    crate::scene::require(
        &dir,
        &[
            "scene.xml",
            "vx300s_dependencies.xml",
            "vx300s_left.xml",
            "vx300s_right.xml",
        ],
        "gym-aloha's MJCF",
    )?;
    let d = dir.display();
    let mut actuators = String::new();
    for side in ["left", "right"] {
        // gym-aloha's actuators (bimanual_viperx_transfer_cube.xml), named.
        for (j, kp, range, force) in [
            ("waist", 800, "-3.14158 3.14158", Some(150)),
            ("shoulder", 1600, "-1.85005 1.25664", Some(300)),
            ("elbow", 800, "-1.76278 1.6057", Some(100)),
            ("forearm_roll", 10, "-3.14158 3.14158", Some(100)),
            ("wrist_angle", 50, "-1.8675 2.23402", None),
            ("wrist_rotate", 20, "-3.14158 3.14158", None),
            ("left_finger", 200, "0.021 0.057", None),
            ("right_finger", 200, "-0.057 -0.021", None),
        ] {
            let force = force
                .map(|f| format!(" forcelimited=\"true\" forcerange=\"-{f} {f}\""))
                .unwrap_or_default();
            actuators.push_str(&format!(
                "    <position name=\"{side}_{j}\" ctrllimited=\"true\" ctrlrange=\"{range}\" joint=\"vx300s_{side}/{j}\" kp=\"{kp}\"{force}/>\n"
            ));
        }
    }
    Ok(format!(
        r#"<mujoco model="ptpdata aloha-return">
  <compiler meshdir="{d}" angle="radian"/>
  <option timestep="0.002"/>
  <include file="{d}/scene.xml"/>
  <include file="{d}/vx300s_dependencies.xml"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{IMAGE}" offheight="{IMAGE}"/></visual>
  <worldbody>
    <include file="{d}/vx300s_left.xml"/>
    <include file="{d}/vx300s_right.xml"/>
    <body name="box" pos="0.1 0.5 0.05">
      <joint name="red_box_joint" type="free" frictionloss="0.01"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="0.002 0.002 0.002"/>
      <geom condim="4" solimp="2 1 0.01" solref="0.01 1" friction="1 0.005 0.0001" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" type="box" name="red_box" rgba="1 0 0 1"/>
    </body>
  </worldbody>
  <actuator>
{actuators}  </actuator>
</mujoco>"#
    ))
}

/// A small deterministic RNG (splitmix64), so that episodes are a function of their seed.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// Seeded.
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    /// Next 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The environment.
pub struct AlohaEnv {
    data: MjData<Arc<MjModel>>,
    scratch: MjData<Arc<MjModel>>,
    cameras: Cameras,
    ik: SiteIk,
    ctrl: Vec<usize>,
    finger_ctrl: [usize; 2],
    finger_qpos: usize,
    cube_qpos: usize,
    cube_body: usize,
    /// (qpos address, actuator, value) of both arms' home pose.
    home: Vec<(usize, usize, f64)>,
    t: usize,
    /// Cube start (xyz).
    pub start: [f64; 3],
    /// The target spot (xy) — the mode nearer the start.
    pub target: [f64; 2],
    max_height: f64,
    max_dist: f64,
    /// How episodes are drawn.
    pub scene: crate::SceneOptions,
}

fn id(model: &MjModel, kind: MjtObjBase, k: &'static str, name: &str) -> Result<usize> {
    crate::scene::id(TASK, model, kind, k, name)
}

impl AlohaEnv {
    /// Loads the scene; `cameras` are rendered at 84×84 (`top`, `right_wrist`; none for a
    /// blind environment, which is much faster).
    pub fn new(cameras: &[&str]) -> Result<AlohaEnv> {
        let xml = scene_xml()?;
        let model = Arc::new(MjModel::from_xml_string(&xml).map_err(|e| Error::Model {
            task: TASK,
            message: e.to_string(),
        })?);
        let (ik, ctrl) = crate::scene::arm(
            TASK,
            &model,
            JOINTS
                .iter()
                .map(|j| (format!("vx300s_right/{j}"), format!("right_{j}"))),
            "cali_right_site1",
        )?;
        let finger = id(
            &model,
            MjtObjBase::mjOBJ_JOINT,
            "joint",
            "vx300s_right/left_finger",
        )?;
        let cube_joint = id(&model, MjtObjBase::mjOBJ_JOINT, "joint", "red_box_joint")?;
        let cube_body = id(&model, MjtObjBase::mjOBJ_BODY, "body", "box")?;
        let finger_ctrl = [
            id(
                &model,
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                "right_left_finger",
            )?,
            id(
                &model,
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                "right_right_finger",
            )?,
        ];
        let cameras = Cameras::new(TASK, &model, cameras, IMAGE, false)?;
        let mut home = Vec::new();
        for side in ["left", "right"] {
            let pose = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.024, -0.024];
            let names = JOINTS
                .iter()
                .copied()
                .chain(["left_finger", "right_finger"]);
            for (j, v) in names.zip(pose) {
                let jid = id(
                    &model,
                    MjtObjBase::mjOBJ_JOINT,
                    "joint",
                    &format!("vx300s_{side}/{j}"),
                )?;
                let act = id(
                    &model,
                    MjtObjBase::mjOBJ_ACTUATOR,
                    "actuator",
                    &format!("{side}_{j}"),
                )?;
                home.push((model.jnt_qposadr()[jid] as usize, act, v));
            }
        }
        let data = MjData::new(model.clone());
        let scratch = MjData::new(model.clone());
        Ok(AlohaEnv {
            ik,
            ctrl,
            finger_ctrl,
            finger_qpos: model.jnt_qposadr()[finger] as usize,
            cube_qpos: model.jnt_qposadr()[cube_joint] as usize,
            cube_body,
            data,
            scratch,
            cameras,
            home,
            t: 0,
            start: [0.0; 3],
            target: [0.0; 2],
            max_height: 0.0,
            max_dist: 0.0,
            scene: crate::SceneOptions::default(),
        })
    }

    /// The right arm's joint angles.
    pub fn arm_q(&self) -> Vec<f64> {
        self.ik.qpos.iter().map(|&a| self.data.qpos()[a]).collect()
    }

    /// The low-dim observation: the right arm's joint angles and the gripper opening.
    pub fn state(&self) -> Vec<f32> {
        let mut s: Vec<f32> = self.arm_q().iter().map(|&q| q as f32).collect();
        s.push(self.gripper() as f32);
        s
    }

    /// Cameras rendered by [`Env::obs`].
    pub fn n_cameras(&self) -> usize {
        self.cameras.len()
    }

    /// Gripper opening in [0, 1].
    pub fn gripper(&self) -> f64 {
        ((self.data.qpos()[self.finger_qpos] - FINGER_CLOSED) / (FINGER_OPEN - FINGER_CLOSED))
            .clamp(0.0, 1.0)
    }

    /// Cube position.
    pub fn cube(&self) -> [f64; 3] {
        self.data.xpos()[self.cube_body]
    }

    /// Solves IK for a pinch-site position with the gripper pointing down, from `q0`.
    pub fn ik(&mut self, q0: &[f64], pos: [f64; 3]) -> Vec<f64> {
        let down: Mat3 = from_axes([0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]);
        self.scratch.qpos_mut().copy_from_slice(self.data.qpos());
        self.ik.solve(&mut self.scratch, q0, pos, &down, 30)
    }

    /// Forward kinematics of the pinch site for right-arm joints `q` (other joints as now).
    pub fn fk(&mut self, q: &[f64]) -> [f64; 3] {
        self.scratch.qpos_mut().copy_from_slice(self.data.qpos());
        for (k, &a) in self.ik.qpos.iter().enumerate() {
            self.scratch.qpos_mut()[a] = q[k];
        }
        self.scratch.kinematics();
        self.scratch.site_xpos()[self.ik.site]
    }

    /// The pinch site's position.
    pub fn pinch(&self) -> [f64; 3] {
        self.data.site_xpos()[self.ik.site]
    }

    /// Control steps taken.
    pub fn t(&self) -> usize {
        self.t
    }
}

impl Env for AlohaEnv {
    fn task(&self) -> &'static str {
        TASK
    }

    fn set_scene(&mut self, scene: crate::SceneOptions) {
        self.scene = scene;
    }

    fn reset(&mut self, seed: u64) -> Result<()> {
        let mut rng = Rng::new(seed);
        self.data.reset();
        // Both arms at gym-aloha's home pose, their targets too.
        for &(q, act, v) in &self.home {
            self.data.qpos_mut()[q] = v;
            self.data.ctrl_mut()[act] = v;
        }
        let x = rng.uniform(0.0, 0.2);
        let y = rng.uniform(0.4, 0.6);
        let c = self.cube_qpos;
        self.data.qpos_mut()[c..c + 7].copy_from_slice(&[x, y, CUBE_HALF, 1.0, 0.0, 0.0, 0.0]);
        self.start = [x, y, CUBE_HALF];
        let d0 = (x - SPOTS[0][0]).hypot(y - SPOTS[0][1]);
        let d1 = (x - SPOTS[1][0]).hypot(y - SPOTS[1][1]);
        self.target = if d0 <= d1 { SPOTS[0] } else { SPOTS[1] };
        self.data.forward();
        self.t = 0;
        self.max_height = 0.0;
        self.max_dist = 0.0;
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Result<()> {
        if action.len() != 7 {
            return Err(Error::Action {
                task: TASK,
                got: action.len(),
                want: 7,
            });
        }
        for (k, &a) in self.ctrl.iter().enumerate() {
            self.data.ctrl_mut()[a] = action[k] as f64;
        }
        let g = (action[6] as f64).clamp(0.0, 1.0);
        let f = FINGER_CLOSED + g * (FINGER_OPEN - FINGER_CLOSED);
        self.data.ctrl_mut()[self.finger_ctrl[0]] = f;
        self.data.ctrl_mut()[self.finger_ctrl[1]] = -f;
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        let c = self.cube();
        self.max_height = self.max_height.max(c[2] - CUBE_HALF);
        self.max_dist = self.max_dist.max(
            ((c[0] - self.start[0]).powi(2)
                + (c[1] - self.start[1]).powi(2)
                + (c[2] - self.start[2]).powi(2))
            .sqrt(),
        );
        self.t += 1;
        Ok(())
    }

    fn obs(&mut self) -> Result<Obs> {
        let state = self.state();
        let images = self.cameras.render(&mut self.data)?;
        Ok(Obs {
            lowdim: vec![
                ("observation.state".into(), state),
                (
                    crate::OBJECT_KEY.into(),
                    crate::object_pose(self.cube(), self.data.xquat()[self.cube_body]),
                ),
            ],
            images,
        })
    }

    fn success(&self) -> bool {
        let c = self.cube();
        let on_table = c[2] < CUBE_HALF + 0.01;
        let near = (c[0] - self.target[0]).hypot(c[1] - self.target[1]) < 0.05;
        self.max_dist > 0.15 && on_table && near
    }

    fn max_steps(&self) -> usize {
        STEPS
    }

    fn action_dim(&self) -> usize {
        7
    }
}

/// The scripted policy: waypoints (pinch-site xyz + gripper), interpolated linearly and followed
/// through IK, with ±3 cm uniform noise on the pinch-site target — fresh at every step as in
/// ldp's `scripted_policy.py` ([`NoiseMode::PerStep`](crate::NoiseMode), the default), or drawn
/// once per waypoint.
pub struct ScriptedPolicy {
    plan: Vec<(usize, [f64; 3], f64)>,
    q: Vec<f64>,
    wiggle: f64,
    /// Per-step noise: its generator and amplitude (None: the waypoints carry the noise).
    step_noise: Option<(Rng, f64)>,
    /// The last pinch-site target.
    pub last_target: [f64; 3],
}

impl ScriptedPolicy {
    /// The plan for the episode `env` was reset to, with noise from `seed`.
    pub fn new(env: &AlohaEnv, seed: u64, noise: f64) -> ScriptedPolicy {
        let mut rng = Rng::new(seed.wrapping_mul(31).wrapping_add(17));
        let per_step = env.scene.noise == crate::NoiseMode::PerStep;
        let step_noise = per_step.then(|| (Rng::new(seed.wrapping_mul(53).wrapping_add(5)), noise));
        let noise = if per_step { 0.0 } else { noise };
        let mut n = |p: [f64; 3], z: bool| -> [f64; 3] {
            [
                p[0] + rng.uniform(-noise, noise),
                p[1] + rng.uniform(-noise, noise),
                if z {
                    p[2] + rng.uniform(-noise, noise)
                } else {
                    p[2]
                },
            ]
        };
        let s = env.start;
        let t = env.target;
        let grasp_z = 0.015;
        let above = [s[0], s[1], 0.14];
        let meet = n(MEET, true);
        let place_above = n([t[0], t[1], 0.14], true);
        let place = [place_above[0], place_above[1], 0.028];
        let plan = vec![
            (0, [0.25, 0.5, 0.25], 1.0),
            (90, above, 1.0),
            (130, [s[0], s[1], grasp_z], 1.0),
            (170, [s[0], s[1], grasp_z], 0.0),
            (200, [s[0], s[1], 0.22], 0.0),
            (240, meet, 0.0),
            (270, meet, 0.0),
            (320, place_above, 0.0),
            (370, place, 0.0),
            (400, place, 1.0),
            (440, [place[0], place[1], 0.2], 1.0),
            (STEPS, [place[0], place[1], 0.2], 1.0),
        ];
        ScriptedPolicy {
            plan,
            q: env.arm_q(),
            wiggle: rng.uniform(0.02, 0.04),
            step_noise,
            last_target: [0.0; 3],
        }
    }

    /// The action at control step `t`.
    pub fn act(&mut self, env: &mut AlohaEnv, t: usize) -> Vec<f32> {
        let k = self
            .plan
            .iter()
            .rposition(|w| w.0 <= t)
            .unwrap_or(0)
            .min(self.plan.len() - 2);
        let (t0, p0, g0) = self.plan[k];
        let (t1, p1, _) = self.plan[k + 1];
        let a = if t1 > t0 {
            ((t - t0) as f64 / (t1 - t0) as f64).clamp(0.0, 1.0)
        } else {
            1.0
        };
        let mut p = [
            p0[0] + a * (p1[0] - p0[0]),
            p0[1] + a * (p1[1] - p0[1]),
            p0[2] + a * (p1[2] - p0[2]),
        ];
        if (240..270).contains(&t) {
            // wiggle at the meeting point
            p[1] += self.wiggle * ((t - 240) as f64 / 30.0 * std::f64::consts::TAU).sin();
        }
        if let Some((rng, s)) = &mut self.step_noise {
            for v in &mut p {
                *v += rng.uniform(-*s, *s);
            }
        }
        // gripper: hold g0 until the next waypoint, except for the close/open segments
        let g = if k + 1 < self.plan.len() && self.plan[k + 1].2 != g0 {
            g0 + a * (self.plan[k + 1].2 - g0)
        } else {
            g0
        };
        // Joint targets move at most MAX_JOINT_STEP per control step: gym-aloha's position
        // actuators have no damping, and a target jump (the first IK solve turns the gripper from
        // pointing forward to pointing down) would swing the light wrist violently.
        let q0 = self.q.clone();
        let want = env.ik(&q0, p);
        self.q = q0
            .iter()
            .zip(&want)
            .map(|(&a, &b)| a + (b - a).clamp(-MAX_JOINT_STEP, MAX_JOINT_STEP))
            .collect();
        self.last_target = p;
        let mut act: Vec<f32> = self.q.iter().map(|&x| x as f32).collect();
        act.push(g as f32);
        act
    }
}
