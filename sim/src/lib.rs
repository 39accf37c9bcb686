//! MuJoCo scenes for ptpdata's long-history tasks: closed-loop environments, scripted
//! collectors and rendering.
//!
//! The paper's long-history datasets exist only as downloads; this crate regenerates them.
//! MuJoCo is the C library from the PyPI `mujoco==3.17.0` wheel (through `mujoco-rs`), robot
//! models come from the `gym-aloha` and `robosuite` wheels (unpacked by `scripts/setup.sh`, never
//! committed), and scenes are composed here — as MJCF that includes those files ([`aloha`]), or
//! with MuJoCo's model-editing API, attaching robosuite's arm, gripper, nut and arena ([`square`]). Rendering is
//! headless EGL on Mesa, with MSAA and shadows off — small cameras render ~100× faster that way.
//!
//! Each task is an [`Env`]: `reset(seed)`, `step(action)`, `obs()`, `success()`, with the same
//! observation and action spaces as the stores its collector writes, so a policy trained on a
//! collected store runs against the same environment in closed loop.
#![warn(missing_docs)]

pub mod aloha;
pub mod collect;
pub mod decision;
pub mod eval;
pub mod ik;
mod scene;
pub mod square;

use std::path::PathBuf;

/// Errors of the simulation crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The assets unpacked by scripts/setup.sh are not where they should be.
    #[error("{}: {what} not found; run scripts/setup.sh (it unpacks the MuJoCo assets from the PyPI wheels) or set PTPDATA_SIM_ASSETS", path.display())]
    Assets {
        /// Where they were looked for.
        path: PathBuf,
        /// What was missing.
        what: String,
    },
    /// MuJoCo refused the composed model.
    #[error("MuJoCo could not load the {task} scene: {message}")]
    Model {
        /// The task.
        task: &'static str,
        /// MuJoCo's message.
        message: String,
    },
    /// The scene lacks an object the task needs.
    #[error("the {task} scene has no {kind} named {name:?}")]
    Missing {
        /// The task.
        task: &'static str,
        /// Object kind.
        kind: &'static str,
        /// Its name.
        name: String,
    },
    /// Headless rendering failed (EGL / Mesa missing?).
    #[error("offscreen rendering failed: {0} (headless rendering needs EGL on Mesa: libegl1 libegl-mesa0 libgl1-mesa-dri)")]
    Render(String),
    /// An action of the wrong size.
    #[error("action has {got} values, the {task} task takes {want}")]
    Action {
        /// The task.
        task: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        want: usize,
    },
    /// A policy could not act (a trained policy's inference failed).
    #[error("the policy failed: {0}")]
    Policy(String),
    /// The store could not be written.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The assets directory (`PTPDATA_SIM_ASSETS` at run time, else the one set up at build time).
pub fn assets_dir() -> PathBuf {
    std::env::var_os("PTPDATA_SIM_ASSETS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("PTPDATA_SIM_ASSETS")))
}

/// The low-dim feature holding the pose of the object to move (the nut, the cube): position (3)
/// and orientation quaternion (4, xyzw), like robomimic's `object` key. It is not the robot's own
/// state: the memory statistic leaves it out (see [`collect::MemoryStat`]), and the experiment's
/// `--obs lowdim` does not observe it, while `--obs lowdim-object` does — the setting in which
/// the policy can see where the object is (to grasp it) but not where it came from (the memory
/// decision), as a camera sees it in the paper.
pub const OBJECT_KEY: &str = "observation.object";

/// square-long's low-dim feature holding the action executed before each frame (zeros at the
/// first): ldp's `past_act` observation. Like [`OBJECT_KEY`] it is not the robot's state (the
/// memory statistic leaves it out); it is stored as kind `other`, so that no default observation
/// takes it (name it to get it), and the experiment observes it only with `--past-act`:
/// past actions as an input can let a policy copy its last action instead of reading the scene
/// (the copycat problem the PTP paper discusses), so it is measured, not assumed.
pub const PAST_ACT_KEY: &str = "observation.past_act";

/// The object pose as [`OBJECT_KEY`] stores it, from a body's position and MuJoCo's wxyz
/// quaternion (MuJoCo keeps a free body's quaternion continuous in time, so no sign flips).
pub(crate) fn object_pose(pos: [f64; 3], wxyz: [f64; 4]) -> Vec<f32> {
    [pos[0], pos[1], pos[2], wxyz[1], wxyz[2], wxyz[3], wxyz[0]]
        .iter()
        .map(|&v| v as f32)
        .collect()
}

/// One observation: named low-dim vectors and RGB images (HWC).
#[derive(Clone, Debug, Default)]
pub struct Obs {
    /// Low-dim observations, by store feature name.
    pub lowdim: Vec<(String, Vec<f32>)>,
    /// Camera images (RGB8 HWC), by store feature name.
    pub images: Vec<(String, Vec<u8>)>,
}

/// How a task's episodes are drawn where ldp's code and an earlier ptpdata default differ
/// (REFERENCE §2b); the defaults are ldp's. Recorded in the store's `env.sim.scene`, and `eval`
/// reads it from the store it is given so that evaluation draws from the training distribution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SceneOptions {
    /// square-long: the nut's orientation at reset.
    #[serde(default)]
    pub nut_yaw: NutYaw,
    /// aloha-return: how the scripted policy's noise is drawn.
    #[serde(default)]
    pub noise: NoiseMode,
}

/// square-long's initial nut orientation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NutYaw {
    /// ldp's runner: quaternion (w, x, y, z) = (-0.984, 0, 0, 0.177), a yaw of -20.4°.
    #[default]
    Fixed,
    /// Uniform in [-π, π) (ptpdata's first collector).
    Random,
}

/// aloha-return's scripted noise.
///
/// The default is *not* ldp's: ldp's scripted policy moves a mocap body that the gripper is welded
/// to, and it adds fresh ±3 cm noise to that target at every step. ptpdata's scene is gym-aloha's
/// joint-position arm driven through IK with a joint-speed limit, and there the same per-step
/// noise breaks the task — measured over 20 scripted episodes (seeds 1000–1019): per-step 1/20
/// successes (9 never grasped the cube, 9 carried it but did not set it down within 5 cm, 1
/// dropped), per-waypoint 20/20. A dataset of mostly failed demonstrations would not test memory,
/// so per-step stays an option (`collect --noise-mode per-step`) until the scene has an
/// end-effector (mocap) controller.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseMode {
    /// ldp's rule: fresh uniform ±noise on the end-effector target at every step.
    PerStep,
    /// One offset per waypoint (ptpdata's collector; see the type's note).
    #[default]
    PerWaypoint,
}

impl NutYaw {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell completions.
    pub const NAMES: &'static [&'static str] = &["fixed", "random"];
}

impl std::str::FromStr for NutYaw {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fixed" => Ok(NutYaw::Fixed),
            "random" => Ok(NutYaw::Random),
            _ => Err(format!(
                "unknown nut yaw {s:?}; expected fixed (ldp's) or random"
            )),
        }
    }
}

impl NoiseMode {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell completions.
    pub const NAMES: &'static [&'static str] = &["per-waypoint", "per-step"];
}

impl std::str::FromStr for NoiseMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "per-step" => Ok(NoiseMode::PerStep),
            "per-waypoint" => Ok(NoiseMode::PerWaypoint),
            _ => Err(format!(
                "unknown noise mode {s:?}; expected per-waypoint or per-step (ldp's rule)"
            )),
        }
    }
}

/// A closed-loop environment with the observation and action spaces of its collected store.
pub trait Env {
    /// Sets how the next episodes are drawn (a task ignores what does not concern it).
    fn set_scene(&mut self, _scene: SceneOptions) {}
    /// Task name (`aloha-return`, `square-long`).
    fn task(&self) -> &'static str;
    /// Resets to the initial state drawn from `seed`.
    fn reset(&mut self, seed: u64) -> Result<()>;
    /// Applies one action (one control step).
    fn step(&mut self, action: &[f32]) -> Result<()>;
    /// The current observation.
    fn obs(&mut self) -> Result<Obs>;
    /// Whether the task has been accomplished.
    fn success(&self) -> bool;
    /// Control steps per episode.
    fn max_steps(&self) -> usize;
    /// Action size.
    fn action_dim(&self) -> usize;
}
