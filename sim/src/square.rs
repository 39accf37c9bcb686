//! Long-horizon Square (REFERENCE §4): a Franka Panda picks robosuite's square nut, starting at a
//! random place on the table, and puts it on the peg **farther** from where the nut started.
//! Halfway through, the robot holds the nut over the middle of the table and the state no longer
//! says which peg that is — a policy has to remember where the nut came from.
//!
//! Scene: composed here with MuJoCo's model-editing API from robosuite 1.5.1's own files — the
//! pegs arena (table, square peg `peg1` at (0.23, 0.1), round peg `peg2` at (0.23, −0.1)), the
//! square nut on a free joint, the Panda (`robot0_`, base at (−0.56, 0, 0.912) as robosuite places
//! it at this table) and its parallel gripper (`gripper0_`) attached to the arm's hand. The arm's
//! visual meshes (OBJ, millions of triangles) are dropped and its collision meshes drawn instead:
//! an 84×84 frame then costs a few milliseconds on llvmpipe instead of ~20. Reflections and the
//! skybox are turned off for the same reason.
//!
//! Control: 10 Hz, 50 physics substeps of 2 ms, 500 control steps at most. An action is the
//! controller's input plus the gripper, as Diffusion Policy's absolute-action robomimic tasks
//! have it (10-d): the target position of the gripper's `grip_site` (3), its target orientation
//! as the first two columns of the rotation matrix (6, the continuous "rotation 6D"
//! representation; orthonormalised here) and the gripper command in [−1 open, 1 closed]. The
//! environment turns that into joint targets by damped-least-squares IK and tracks them with a
//! computed-torque PD law on robosuite's torque motors (mass matrix and bias forces from MuJoCo).
//! The gripper is driven as robosuite's `PandaGripper.format_action` drives it: only the command's
//! *sign* counts, integrated at [`GRIPPER_SPEED`] per 2 ms physics step into a state clipped to
//! [−1, 1] that is mapped onto the fingers' control range — so any positive command closes the
//! gripper fully (in 0.4 s from open), any negative one opens it, and 0 holds it. (Before
//! 2026-12-22 the command was mapped linearly onto the finger targets: a diffusion policy's 0.6
//! near the open/close transitions halved the grip force, and 0.2 gave none.)
//! Observations: `agentview` and `robot0_eye_in_hand` RGB 84×84, `observation.eef_pos` (3),
//! `observation.eef_quat` (4, xyzw, sign kept continuous within an episode) and
//! `observation.gripper_qpos` (2), like robomimic's, and the nut's pose `observation.object`
//! (position 3 + quaternion xyzw 4; robomimic's `object` key has these and their relative forms),
//! and `observation.past_act` (10): the action executed before the frame, zeros at the first —
//! ldp's `past_act` observation, which the experiment observes only with `--past-act`.
//!
//! Success (robosuite's `on_peg`): the nut's centre within 3 cm of the target peg in x and y, and
//! lower than 5 cm above the table.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::aloha::Rng;
use crate::ik::{Mat3, SiteIk};
use crate::scene::Cameras;
use crate::{assets_dir, Env, Error, Obs, Result};

const TASK: &str = "square-long";
/// Control steps per episode at most.
pub const MAX_STEPS: usize = 500;
/// Physics substeps per control step (2 ms physics, 10 Hz control).
pub const SUBSTEPS: usize = 50;
/// Control rate.
pub const FPS: f64 = 10.0;
/// Image side.
pub const IMAGE: usize = 84;
/// Action size: grip-site position (3), rotation 6D (6), gripper (1).
pub const ACTION_DIM: usize = 10;
/// The nut's yaw in ldp's square-long runner: robosuite quaternion (w, x, y, z) =
/// (-0.98421243, 0, 0, 0.17699121) (`robomimic_square_long_image_runner.py`'s reset state), i.e.
/// 2·atan2(0.17699121, -0.98421243) − 2π.
pub const LDP_NUT_YAW: f64 = -0.355_857;

/// Peg positions (xy): `peg1` (square), `peg2` (round).
pub const PEGS: [[f64; 2]; 2] = [[0.23, 0.1], [0.23, -0.1]];
/// The pegs' body names in the arena.
pub const PEG_NAMES: [&str; 2] = ["peg1", "peg2"];
/// Table top height.
pub const TABLE_TOP: f64 = 0.8;
/// Cameras, as robomimic names them.
pub const CAMERAS: [&str; 2] = ["agentview", "robot0_eye_in_hand"];
/// Where the nut's centre starts: x, y ranges (ldp's runner).
pub const NUT_X: (f64, f64) = (-0.2, 0.0);
/// See [`NUT_X`].
pub const NUT_Y: (f64, f64) = (-0.2, 0.2);
/// The nut's handle, from its centre along its local x.
pub const HANDLE: f64 = 0.054;
/// robosuite's Panda home pose.
const HOME: [f64; 7] = [
    0.0,
    std::f64::consts::PI / 16.0,
    0.0,
    -std::f64::consts::PI / 2.0 - std::f64::consts::PI / 3.0,
    0.0,
    std::f64::consts::PI - 0.2,
    std::f64::consts::PI / 4.0,
];
/// Computed-torque PD gains (rad/s² per rad, per rad/s): ~20 rad/s bandwidth, critically damped.
const KP: f64 = 400.0;
const KD: f64 = 40.0;
const FINGER_OPEN: f64 = 0.04;
/// How far robosuite's Panda gripper state moves per physics step (`PandaGripper.speed`), towards
/// the command's sign.
pub const GRIPPER_SPEED: f64 = 0.01;
/// What a store's `env.sim.gripper` says of the gripper model (collect records it, so stores of
/// the linear model made before are told apart).
pub const GRIPPER_MODEL: &str =
    "robosuite PandaGripper: sign(command) integrated at 0.01 per 2 ms step, clipped to [-1, 1]";
const NUT_HALF_HEIGHT: f64 = 0.01;

fn edit(e: impl std::fmt::Display) -> Error {
    Error::Model {
        task: TASK,
        message: e.to_string(),
    }
}

/// The composed model: robosuite's arena, nut, Panda and gripper.
pub fn model() -> Result<MjModel> {
    let dir = assets_dir().join("robosuite");
    crate::scene::require(
        &dir,
        &[
            "arenas/pegs_arena.xml",
            "objects/square-nut.xml",
            "robots/panda/robot.xml",
            "grippers/panda_gripper.xml",
        ],
        "robosuite's MJCF",
    )?;
    let d = dir.display();
    let top = format!(
        r#"<mujoco model="ptpdata square-long">
  <compiler angle="radian" texturedir="{d}/arenas/"/>
  <option timestep="0.002" cone="elliptic" impratio="20"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{IMAGE}" offheight="{IMAGE}"/><map znear="0.01"/></visual>
  <asset><model name="nut" file="{d}/objects/square-nut.xml"/></asset>
  <include file="{d}/arenas/pegs_arena.xml"/>
  <worldbody>
    <body name="nut" pos="-0.1 0 {z}">
      <freejoint name="nut_joint"/>
      <attach model="nut" body="object" prefix="nut_"/>
    </body>
  </worldbody>
</mujoco>"#,
        z = TABLE_TOP + NUT_HALF_HEIGHT
    );
    let mut scene = MjSpec::from_xml_string(&top).map_err(edit)?;
    let mut robot = MjSpec::from_xml(dir.join("robots/panda/robot.xml")).map_err(edit)?;
    // Drop the arm's OBJ visual meshes and the geoms that draw them; the collision meshes are
    // drawn in Panda white instead.
    while let Some(g) = robot.geom_iter_mut().find(|g| {
        g.group() == 1 && g.contype() == 0 && g.conaffinity() == 0 && g.meshname().contains("_vis")
    }) {
        // SAFETY: each handle is deleted once and not used afterwards.
        unsafe { g.delete() }.map_err(edit)?;
    }
    while let Some(m) = robot
        .mesh_iter_mut()
        .find(|m| m.file().contains("obj_meshes"))
    {
        // SAFETY: as above.
        unsafe { m.delete() }.map_err(edit)?;
    }
    for g in robot.geom_iter_mut() {
        *g.rgba_mut() = [0.92, 0.92, 0.92, 1.0];
    }
    let frame = scene.world_body_mut().add_frame();
    *frame.pos_mut() = [-0.56, 0.0, 0.912];
    frame
        .attach_by_deep_copy(&mut robot, "robot0_", "")
        .map_err(edit)?;
    let mut gripper = MjSpec::from_xml(dir.join("grippers/panda_gripper.xml")).map_err(edit)?;
    scene
        .body_mut("robot0_right_hand")
        .ok_or_else(|| Error::Missing {
            task: TASK,
            kind: "body",
            name: "robot0_right_hand".into(),
        })?
        .attach_by_deep_copy(&mut gripper, "gripper0_", "")
        .map_err(edit)?;
    for m in scene.material_iter_mut() {
        m.set_reflectance(0.0);
    }
    while let Some(t) = scene
        .texture_iter_mut()
        .find(|t| t.type_() == MjtTexture::mjTEXTURE_SKYBOX)
    {
        // SAFETY: as above.
        unsafe { t.delete() }.map_err(edit)?;
    }
    scene.compile().map_err(edit)
}

fn id(model: &MjModel, kind: MjtObjBase, k: &'static str, name: &str) -> Result<usize> {
    crate::scene::id(TASK, model, kind, k, name)
}

/// Rotation about world z by `yaw`, applied to `r`.
pub fn yawed(r: &Mat3, yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    let mut o = [0.0; 9];
    for j in 0..3 {
        o[j] = c * r[j] - s * r[3 + j];
        o[3 + j] = s * r[j] + c * r[3 + j];
        o[6 + j] = r[6 + j];
    }
    o
}

/// The rotation 6D of `r` (its first two columns).
pub fn rot6(r: &Mat3) -> [f64; 6] {
    [r[0], r[3], r[6], r[1], r[4], r[7]]
}

/// The rotation whose first two columns are (Gram–Schmidt) `v`'s two halves.
pub fn from_rot6(v: &[f64]) -> Mat3 {
    let norm = |a: [f64; 3]| {
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt().max(1e-9);
        [a[0] / n, a[1] / n, a[2] / n]
    };
    let x = norm([v[0], v[1], v[2]]);
    let b = [v[3], v[4], v[5]];
    let d = x[0] * b[0] + x[1] * b[1] + x[2] * b[2];
    let y = norm([b[0] - d * x[0], b[1] - d * x[1], b[2] - d * x[2]]);
    let z = [
        x[1] * y[2] - x[2] * y[1],
        x[2] * y[0] - x[0] * y[2],
        x[0] * y[1] - x[1] * y[0],
    ];
    [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]
}

/// Quaternion (w, x, y, z) of a rotation matrix.
pub fn mat_quat(m: &Mat3) -> [f64; 4] {
    let mut q = [0.0; 4];
    mujoco_rs::wrappers::fun::utility::mju_mat_2_quat(&mut q, m);
    q
}

/// The environment.
pub struct SquareEnv {
    data: MjData<Arc<MjModel>>,
    scratch: MjData<Arc<MjModel>>,
    cameras: Cameras,
    ik: SiteIk,
    ctrl: Vec<usize>,
    finger_ctrl: [usize; 2],
    finger_qpos: [usize; 2],
    nut_qpos: usize,
    nut_body: usize,
    handle_site: usize,
    mass: Vec<f64>,
    /// The arm motors' torque limits.
    torque: Vec<[f64; 2]>,
    /// Joint targets of the last control step (for the in-step interpolation).
    q_target: Vec<f64>,
    last_quat: [f64; 4],
    t: usize,
    /// The gripper's state, −1 open .. 1 closed (robosuite's `current_action`).
    grip: f64,
    /// The action of the last step (zeros after a reset): [`crate::PAST_ACT_KEY`].
    past_act: Vec<f32>,
    /// The nut's start (centre xyz) and yaw.
    pub start: [f64; 3],
    /// The nut's start yaw.
    pub start_yaw: f64,
    /// The target peg (0: `peg1`, 1: `peg2`) — the one farther from the start.
    pub target: usize,
    /// Orientation of the grip site at the home pose, made exactly pointing down.
    pub down: Mat3,
    /// How episodes are drawn.
    pub scene: crate::SceneOptions,
    /// The closing direction of the fingers in the grip site's frame (unit, horizontal).
    pub finger_axis: [f64; 3],
}

impl SquareEnv {
    /// Loads the scene; `cameras` (of [`CAMERAS`]) are rendered at 84×84 (none for a blind
    /// environment).
    pub fn new(cameras: &[&str]) -> Result<SquareEnv> {
        let model = Arc::new(model()?);
        let (ik, ctrl) = crate::scene::arm(
            TASK,
            &model,
            (1..=7).map(|j| (format!("robot0_joint{j}"), format!("robot0_torq_j{j}"))),
            "gripper0_grip_site",
        )?;
        let mut finger_qpos = [0; 2];
        let mut finger_ctrl = [0; 2];
        for k in 0..2 {
            let j = id(
                &model,
                MjtObjBase::mjOBJ_JOINT,
                "joint",
                &format!("gripper0_finger_joint{}", k + 1),
            )?;
            finger_qpos[k] = model.jnt_qposadr()[j] as usize;
            finger_ctrl[k] = id(
                &model,
                MjtObjBase::mjOBJ_ACTUATOR,
                "actuator",
                &format!("gripper0_gripper_finger_joint{}", k + 1),
            )?;
        }
        let nut_joint = id(&model, MjtObjBase::mjOBJ_JOINT, "joint", "nut_joint")?;
        let nut_body = id(&model, MjtObjBase::mjOBJ_BODY, "body", "nut")?;
        let handle_site = id(&model, MjtObjBase::mjOBJ_SITE, "site", "nut_handle_site")?;
        // robosuite's sites (grip-site markers, the nut's handle dot) are debug drawings.
        let cameras = Cameras::new(TASK, &model, cameras, IMAGE, true)?;
        let nv = model.ffi().nv as usize;
        let torque = ctrl
            .iter()
            .map(|&c| model.actuator_ctrlrange()[c])
            .collect();
        let mut env = SquareEnv {
            data: MjData::new(model.clone()),
            scratch: MjData::new(model.clone()),
            cameras,
            ik,
            ctrl,
            finger_ctrl,
            finger_qpos,
            nut_qpos: model.jnt_qposadr()[nut_joint] as usize,
            nut_body,
            handle_site,
            mass: vec![0.0; nv * nv],
            torque,
            q_target: HOME.to_vec(),
            last_quat: [1.0, 0.0, 0.0, 0.0],
            t: 0,
            grip: -1.0,
            past_act: vec![0.0; ACTION_DIM],
            start: [0.0; 3],
            start_yaw: 0.0,
            target: 0,
            down: [0.0; 9],
            scene: crate::SceneOptions::default(),
            finger_axis: [0.0; 3],
        };
        env.reset(0)?;
        // The home grip-site frame, made exactly pointing down (z axis to −z world).
        let m = env.data.site_xmat()[env.ik.site];
        let x = [m[0], m[3], 0.0];
        let n = x[0].hypot(x[1]);
        let x = [x[0] / n, x[1] / n, 0.0];
        env.down = crate::ik::from_axes(x, [x[1], -x[0], 0.0], [0.0, 0.0, -1.0]);
        // Which way the fingers close, in the site frame.
        let l = env.body_pos("gripper0_leftfinger")?;
        let r = env.body_pos("gripper0_rightfinger")?;
        let w = [l[0] - r[0], l[1] - r[1], l[2] - r[2]];
        let mut a = [0.0; 3];
        for (j, aj) in a.iter_mut().enumerate() {
            *aj = (0..3).map(|i| m[i * 3 + j] * w[i]).sum::<f64>();
        }
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt().max(1e-9);
        env.finger_axis = [a[0] / n, a[1] / n, a[2] / n];
        Ok(env)
    }

    fn body_pos(&self, name: &str) -> Result<[f64; 3]> {
        let b = id(self.data.model(), MjtObjBase::mjOBJ_BODY, "body", name)?;
        Ok(self.data.xpos()[b])
    }

    /// The arm's joint angles.
    pub fn arm_q(&self) -> Vec<f64> {
        self.ik.qpos.iter().map(|&a| self.data.qpos()[a]).collect()
    }

    /// The grip site's position.
    pub fn eef_pos(&self) -> [f64; 3] {
        self.data.site_xpos()[self.ik.site]
    }

    /// The grip site's orientation.
    pub fn eef_mat(&self) -> Mat3 {
        self.data.site_xmat()[self.ik.site]
    }

    /// The nut's centre.
    pub fn nut(&self) -> [f64; 3] {
        self.data.xpos()[self.nut_body]
    }

    /// The nut's yaw (about world z).
    pub fn nut_yaw(&self) -> f64 {
        let m = self.data.xmat()[self.nut_body];
        m[3].atan2(m[0])
    }

    /// The nut's handle (grasp point).
    pub fn handle(&self) -> [f64; 3] {
        self.data.site_xpos()[self.handle_site]
    }

    /// The fingers' joint positions.
    pub fn gripper_qpos(&self) -> [f64; 2] {
        [
            self.data.qpos()[self.finger_qpos[0]],
            self.data.qpos()[self.finger_qpos[1]],
        ]
    }

    /// The low-dim observation: eef position, quaternion (xyzw, continuous sign), gripper.
    pub fn lowdim(&mut self) -> [Vec<f32>; 3] {
        let p = self.eef_pos();
        let q = mat_quat(&self.eef_mat());
        let dot: f64 = q.iter().zip(&self.last_quat).map(|(a, b)| a * b).sum();
        let q = if dot < 0.0 {
            [-q[0], -q[1], -q[2], -q[3]]
        } else {
            q
        };
        self.last_quat = q;
        let g = self.gripper_qpos();
        [
            p.iter().map(|&x| x as f32).collect(),
            vec![q[1] as f32, q[2] as f32, q[3] as f32, q[0] as f32],
            g.iter().map(|&x| x as f32).collect(),
        ]
    }

    /// Cameras rendered by [`Env::obs`].
    pub fn n_cameras(&self) -> usize {
        self.cameras.len()
    }

    /// Control steps taken.
    pub fn t(&self) -> usize {
        self.t
    }

    /// Joint targets for a grip-site pose, from the last targets (IK on a scratch copy).
    fn ik(&mut self, pos: [f64; 3], rot: &Mat3) -> Vec<f64> {
        self.scratch.qpos_mut().copy_from_slice(self.data.qpos());
        let q0 = self.q_target.clone();
        self.ik.solve(&mut self.scratch, &q0, pos, rot, 20)
    }
}

impl Env for SquareEnv {
    fn task(&self) -> &'static str {
        TASK
    }

    fn set_scene(&mut self, scene: crate::SceneOptions) {
        self.scene = scene;
    }

    fn reset(&mut self, seed: u64) -> Result<()> {
        let mut rng = Rng::new(seed);
        self.data.reset();
        for (k, &a) in self.ik.qpos.iter().enumerate() {
            self.data.qpos_mut()[a] = HOME[k];
        }
        for k in 0..2 {
            let v = if k == 0 { FINGER_OPEN } else { -FINGER_OPEN };
            self.data.qpos_mut()[self.finger_qpos[k]] = v;
            self.data.ctrl_mut()[self.finger_ctrl[k]] = v;
        }
        self.grip = -1.0;
        self.past_act = vec![0.0; ACTION_DIM];
        let x = rng.uniform(NUT_X.0, NUT_X.1);
        let y = rng.uniform(NUT_Y.0, NUT_Y.1);
        // drawn in both modes, so that x and y of a seed do not depend on the mode
        let random_yaw = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
        let yaw = match self.scene.nut_yaw {
            crate::NutYaw::Fixed => LDP_NUT_YAW,
            crate::NutYaw::Random => random_yaw,
        };
        let z = TABLE_TOP + NUT_HALF_HEIGHT;
        let (s, c) = (yaw / 2.0).sin_cos();
        let a = self.nut_qpos;
        self.data.qpos_mut()[a..a + 7].copy_from_slice(&[x, y, z, c, 0.0, 0.0, s]);
        self.start = [x, y, z];
        self.start_yaw = yaw;
        let d = |p: [f64; 2]| (x - p[0]).hypot(y - p[1]);
        self.target = if d(PEGS[0]) >= d(PEGS[1]) { 0 } else { 1 };
        self.q_target = HOME.to_vec();
        self.data.forward();
        self.last_quat = mat_quat(&self.eef_mat());
        let big = self
            .last_quat
            .iter()
            .copied()
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(1.0);
        if big < 0.0 {
            self.last_quat = self.last_quat.map(|v| -v);
        }
        self.t = 0;
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Result<()> {
        if action.len() != ACTION_DIM {
            return Err(Error::Action {
                task: TASK,
                got: action.len(),
                want: ACTION_DIM,
            });
        }
        self.past_act.copy_from_slice(action);
        let a: Vec<f64> = action.iter().map(|&v| v as f64).collect();
        let rot = from_rot6(&a[3..9]);
        let q1 = self.ik([a[0], a[1], a[2]], &rot);
        let q0 = std::mem::replace(&mut self.q_target, q1.clone());
        // robosuite: sign(action), 0 for 0 (and here for NaN).
        let dir = if a[9] > 0.0 {
            1.0
        } else if a[9] < 0.0 {
            -1.0
        } else {
            0.0
        };
        let nv = self.mass.len().isqrt();
        for s in 0..SUBSTEPS {
            self.grip = (self.grip + GRIPPER_SPEED * dir).clamp(-1.0, 1.0);
            let g = ((1.0 - self.grip) / 2.0) * FINGER_OPEN;
            self.data.ctrl_mut()[self.finger_ctrl[0]] = g;
            self.data.ctrl_mut()[self.finger_ctrl[1]] = -g;
            // Joint targets move linearly from the last control step's to this one's.
            let f = (s + 1) as f64 / SUBSTEPS as f64;
            self.data.full_m(&mut self.mass).expect("buffer is nv × nv");
            let err: [f64; 7] = std::array::from_fn(|k| {
                let qd = q0[k] + f * (q1[k] - q0[k]);
                KP * (qd - self.data.qpos()[self.ik.qpos[k]])
                    - KD * self.data.qvel()[self.ik.dofs[k]]
            });
            for k in 0..7 {
                let dk = self.ik.dofs[k];
                let mut tau = self.data.qfrc_bias()[dk];
                for (j, e) in err.iter().enumerate() {
                    tau += self.mass[dk * nv + self.ik.dofs[j]] * e;
                }
                let c = self.ctrl[k];
                self.data.ctrl_mut()[c] = tau.clamp(self.torque[k][0], self.torque[k][1]);
            }
            self.data.step();
        }
        self.t += 1;
        Ok(())
    }

    fn obs(&mut self) -> Result<Obs> {
        let [p, q, g] = self.lowdim();
        let images = self.cameras.render(&mut self.data)?;
        Ok(Obs {
            lowdim: vec![
                ("observation.eef_pos".into(), p),
                ("observation.eef_quat".into(), q),
                ("observation.gripper_qpos".into(), g),
                (
                    crate::OBJECT_KEY.into(),
                    crate::object_pose(self.nut(), self.data.xquat()[self.nut_body]),
                ),
                (crate::PAST_ACT_KEY.into(), self.past_act.clone()),
            ],
            images,
        })
    }

    fn success(&self) -> bool {
        let n = self.nut();
        let p = PEGS[self.target];
        (n[0] - p[0]).abs() < 0.03 && (n[1] - p[1]).abs() < 0.03 && n[2] < TABLE_TOP + 0.05
    }

    fn max_steps(&self) -> usize {
        MAX_STEPS
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }
}

/// What a segment of the scripted plan moves the grip site to.
#[derive(Clone, Copy, Debug)]
enum Goal {
    /// A fixed point.
    At([f64; 3]),
    /// Straight up (or down) to height `z` from where the segment starts.
    Lift(f64),
    /// Above (or at) the nut's handle by `dz`, tracked live.
    Handle(f64),
    /// Where the grip site puts the nut's centre above the target peg at height `z`, tracked
    /// live from the nut's pose in the hand.
    NutOver(f64),
    /// Circling `centre` with radius `r`, `turns` times.
    Circle([f64; 3], f64, f64),
}

#[derive(Clone, Copy, Debug)]
struct Segment {
    steps: usize,
    goal: Goal,
    /// Gripper command during the segment (−1 open, 1 closed).
    grip: f64,
    /// Yaw to turn to (None: keep).
    yaw: Option<Yaw>,
}

#[derive(Clone, Copy, Debug)]
enum Yaw {
    /// Fingers across the handle.
    Grasp,
    /// The nut's sides square with the table (so it slides onto either peg).
    Square,
}

fn wrap(a: f64, period: f64) -> f64 {
    a - period * (a / period).round()
}

/// Grip-site yaws (about world z, from the home orientation) the wrist can turn to with some
/// margin: joint 7 starts at π/4 of its ±2.9 rad, and turning it by +Δ turns the hand by −Δ.
const YAW_RANGE: (f64, f64) = (-1.8, 3.3);

/// The grasp yaw for a nut at yaw `psi`: the closing axis (site x) along the nut's local y,
/// i.e. `psi` modulo π, taken nearest the middle of the wrist's range.
fn grasp_yaw(psi: f64) -> f64 {
    let mid = 0.5 * (YAW_RANGE.0 + YAW_RANGE.1);
    mid + wrap(psi - mid, std::f64::consts::PI)
}

/// The yaw to carry the nut at, from the current grip yaw `yaw` and the nut's yaw `psi`: the
/// nut's sides square with the table (so it slides onto either peg) and its handle pointing to
/// the robot if the wrist can turn that far, else to a side, never away (the arm could not reach
/// over the peg).
fn place_yaw(yaw: f64, psi: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI, TAU};
    let turns = |want: f64| {
        let d = wrap(want - psi, TAU);
        [yaw + d, yaw + d + TAU, yaw + d - TAU]
            .into_iter()
            .filter(|y| (YAW_RANGE.0..=YAW_RANGE.1).contains(y))
            .min_by(|a, b| (a - yaw).abs().total_cmp(&(b - yaw).abs()))
    };
    // Handle to the robot if the wrist can turn there, else to the nearer side.
    turns(PI)
        .or_else(|| {
            [turns(FRAC_PI_2), turns(-FRAC_PI_2)]
                .into_iter()
                .flatten()
                .min_by(|a, b| (a - yaw).abs().total_cmp(&(b - yaw).abs()))
        })
        .unwrap_or(yaw)
}

/// The scripted policy: pick the nut by its handle, lift it, take it on a detour to a hover
/// point over the middle of the table and circle there (the state then says nothing about the
/// target), square it up, carry it over the peg farther from where it started, lower it onto
/// the peg, release and back off. Waypoint positions, heights, the detour and the phase
/// durations are drawn per episode (noise `σ` in metres, durations ±25 %); the grasp and the
/// placement track the nut's actual pose, closed loop.
pub struct ScriptedPolicy {
    plan: Vec<Segment>,
    seg: usize,
    seg_t: usize,
    from: [f64; 3],
    from_yaw: f64,
    pos: [f64; 3],
    yaw: f64,
    yaw_goal: f64,
    trim: [f64; 2],
    /// Steps in the plan.
    pub steps: usize,
}

impl ScriptedPolicy {
    /// The plan for the episode `env` was reset to, with noise from `seed`.
    pub fn new(env: &SquareEnv, seed: u64, noise: f64) -> ScriptedPolicy {
        let mut rng = Rng::new(seed.wrapping_mul(0x5851_F42D).wrapping_add(7));
        let mut dur = |n: f64| (n * rng.uniform(0.8, 1.25)).round() as usize;
        let mut r = Rng::new(seed.wrapping_mul(977).wrapping_add(3));
        let mut jit = |s: f64| r.uniform(-s, s);
        let lift = 1.0 + jit(noise);
        let hover = [-0.08 + jit(noise), jit(2.0 * noise), 1.02 + jit(noise)];
        let via = [-0.12 + jit(0.06), 0.0 + jit(0.15), 1.05 + jit(noise)];
        let radius = 0.03 + jit(0.01);
        let turns = 1.0 + jit(0.25);
        let over = 1.0 + jit(noise).abs();
        let seg = |steps, goal, grip, yaw| Segment {
            steps,
            goal,
            grip,
            yaw,
        };
        let plan = vec![
            seg(dur(25.0), Goal::Handle(0.09), -1.0, Some(Yaw::Grasp)),
            seg(dur(15.0), Goal::Handle(0.0), -1.0, Some(Yaw::Grasp)),
            seg(8, Goal::Handle(0.0), 1.0, None),
            seg(dur(15.0), Goal::Lift(lift), 1.0, None),
            seg(dur(25.0), Goal::At(via), 1.0, None),
            seg(dur(20.0), Goal::At(hover), 1.0, Some(Yaw::Square)),
            seg(dur(50.0), Goal::Circle(hover, radius, turns), 1.0, None),
            seg(dur(30.0), Goal::NutOver(over), 1.0, None),
            seg(dur(10.0), Goal::NutOver(over), 1.0, None),
            seg(dur(25.0), Goal::NutOver(TABLE_TOP + 0.035), 1.0, None),
            seg(6, Goal::NutOver(TABLE_TOP + 0.035), -1.0, None),
            seg(dur(15.0), Goal::Lift(lift), -1.0, None),
        ];
        let steps = plan.iter().map(|s| s.steps).sum();
        let p = env.eef_pos();
        ScriptedPolicy {
            plan,
            seg: 0,
            seg_t: 0,
            from: p,
            from_yaw: 0.0,
            pos: p,
            yaw: 0.0,
            yaw_goal: 0.0,
            trim: [0.0; 2],
            steps,
        }
    }

    /// The action at the next control step (the policy keeps its own clock).
    pub fn act(&mut self, env: &SquareEnv) -> Vec<f32> {
        while self.seg + 1 < self.plan.len() && self.seg_t >= self.plan[self.seg].steps {
            self.seg += 1;
            self.seg_t = 0;
        }
        let s = self.plan[self.seg];
        if self.seg_t == 0 {
            self.from = self.pos;
            self.from_yaw = self.yaw;
            self.yaw_goal = match s.yaw {
                None => self.yaw,
                Some(Yaw::Grasp) => grasp_yaw(env.nut_yaw()),
                Some(Yaw::Square) => place_yaw(self.yaw, env.nut_yaw()),
            };
        }
        let a = ((self.seg_t + 1) as f64 / s.steps.max(1) as f64).min(1.0);
        let e = a * a * (3.0 - 2.0 * a);
        let goal = match s.goal {
            Goal::At(p) => p,
            Goal::Lift(z) => [self.from[0], self.from[1], z],
            Goal::Handle(dz) => {
                let h = env.handle();
                [h[0], h[1], h[2] + dz]
            }
            Goal::NutOver(z) => {
                let n = env.nut();
                let p = env.eef_pos();
                let peg = PEGS[env.target];
                let err = [peg[0] - n[0], peg[1] - n[1]];
                if err[0].hypot(err[1]) < 0.02 {
                    // integral action on the tracking error that is left near the peg
                    self.trim[0] += 0.3 * err[0];
                    self.trim[1] += 0.3 * err[1];
                }
                [
                    peg[0] + p[0] - n[0] + self.trim[0],
                    peg[1] + p[1] - n[1] + self.trim[1],
                    z + p[2] - n[2],
                ]
            }
            Goal::Circle(c, r, turns) => {
                let ph = a * turns * std::f64::consts::TAU;
                [c[0] + r * ph.sin(), c[1] + r * (1.0 - ph.cos()), c[2]]
            }
        };
        self.pos = match s.goal {
            Goal::Circle(..) => goal,
            _ => [0, 1, 2].map(|i| self.from[i] + e * (goal[i] - self.from[i])),
        };
        self.yaw = self.from_yaw + e * (self.yaw_goal - self.from_yaw);
        self.seg_t += 1;
        let rot = rot6(&yawed(&env.down, self.yaw));
        let mut act: Vec<f32> = self.pos.iter().chain(&rot).map(|&v| v as f32).collect();
        act.push(s.grip as f32);
        act
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_6d_round_trips_and_orthonormalises() {
        let r = yawed(
            &crate::ik::from_axes([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]),
            0.7,
        );
        let back = from_rot6(&rot6(&r));
        for (a, b) in r.iter().zip(&back) {
            assert!((a - b).abs() < 1e-12, "{r:?} vs {back:?}");
        }
        // A scaled, skewed 6D still gives a rotation.
        let m = from_rot6(&[2.0, 0.0, 0.0, 0.3, 0.5, 0.0]);
        assert!(
            (m[0] - 1.0).abs() < 1e-12 && (m[4] - 1.0).abs() < 1e-12 && (m[8] - 1.0).abs() < 1e-12
        );
        let q = mat_quat(&m);
        assert!((q[0] - 1.0).abs() < 1e-12, "{q:?}");
    }

    #[test]
    fn carry_yaws_square_the_nut_within_the_wrists_reach() {
        use std::f64::consts::{FRAC_PI_2, PI};
        for k in 0..64 {
            let psi = -PI + k as f64 * 0.1;
            let g = grasp_yaw(psi);
            assert!((YAW_RANGE.0..=YAW_RANGE.1).contains(&g), "{psi} → {g}");
            assert!(wrap(g - psi, PI).abs() < 1e-9, "fingers across the handle");
            // the nut turns with the hand; it ends squared, handle not pointing away (+x)
            let y = place_yaw(g, psi);
            assert!((YAW_RANGE.0..=YAW_RANGE.1).contains(&y));
            let nut = psi + (y - g);
            assert!(wrap(nut, FRAC_PI_2).abs() < 1e-9, "squared: {nut}");
            assert!(nut.cos() < 0.5, "handle away from the robot: {nut}");
        }
    }
}
