//! `ptpdata collect aloha-return|square-long --episodes N --out STORE`: scripted demonstrations
//! in MuJoCo.

use crate::choices::choices;
use ptpdata_sim::{NoiseMode, NutYaw};
use std::path::PathBuf;

use anyhow::Context;
use clap::{Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ptpdata_schemas::WriteMode;
use ptpdata_sim::aloha::AlohaEnv;
use ptpdata_sim::collect::{collect, CollectOptions, CollectReport};
use ptpdata_sim::square::SquareEnv;

use crate::util::print_json;

#[derive(Subcommand, Debug)]
pub enum CollectCommand {
    /// ALOHA pick-centre-return: the right ViperX arm picks a cube, carries it to the centre and
    /// wiggles it, then puts it back on the start spot nearer to where it began (50 Hz, 500
    /// steps; cameras top and right_wrist 84x84; 7-d state and actions).
    #[command(name = "aloha-return")]
    AlohaReturn {
        #[command(flatten)]
        args: Args,
        /// Cameras to render, comma-separated.
        #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Camera::Top, Camera::RightWrist])]
        cameras: Vec<Camera>,
    },
    /// Long-horizon Square: a Franka Panda picks robosuite's square nut from a random place and
    /// puts it on the peg farther from where it started, after a detour over the middle of the
    /// table (10 Hz, ~250 steps; cameras agentview and robot0_eye_in_hand 84x84; eef pos/quat and
    /// gripper; 10-d actions: grip-site position, rotation 6D, gripper).
    #[command(name = "square-long")]
    SquareLong {
        #[command(flatten)]
        args: Args,
        /// Cameras to render, comma-separated.
        #[arg(long, value_enum, value_delimiter = ',', default_values_t = [SquareCamera::Agentview, SquareCamera::Robot0EyeInHand])]
        cameras: Vec<SquareCamera>,
    },
}

/// Cameras of square-long.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum SquareCamera {
    /// The front camera looking at the robot over the table.
    Agentview,
    /// The camera in the hand.
    #[value(name = "robot0_eye_in_hand")]
    Robot0EyeInHand,
}

/// Cameras of aloha-return.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum Camera {
    /// The overhead camera.
    Top,
    /// The camera on the right wrist.
    RightWrist,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// The store to write.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Seed of episode 0 (episode i uses seed + i): scene draw and policy noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scripted-policy noise (metres, uniform ±).
    #[arg(long, default_value_t = 0.03)]
    pub noise: f64,
    /// square-long: the nut's orientation at reset — fixed (ldp's runner: quaternion wxyz
    /// (-0.984, 0, 0, 0.177)) or random (uniform yaw).
    #[arg(long, default_value = "fixed", value_parser = choices::<NutYaw>(NutYaw::NAMES))]
    pub nut_yaw: NutYaw,
    /// aloha-return: per-waypoint (one offset per waypoint) or per-step (ldp's rule: fresh noise
    /// on the end-effector target at every step; with this scene's joint-position arm it breaks
    /// the scripted policy, 1 success in 20 — see docs/sim.md).
    #[arg(long, default_value = "per-waypoint", value_parser = choices::<NoiseMode>(NoiseMode::NAMES))]
    pub noise_mode: NoiseMode,
    /// Parallel workers (default: all cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Drop failed episodes (default: keep them, in split "failed"; successes in "success").
    #[arg(long)]
    pub only_success: bool,
    /// Replace an existing store (atomically).
    #[arg(long)]
    pub overwrite: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl CollectCommand {
    pub fn run(&self) -> anyhow::Result<i32> {
        let (a, task, cameras): (&Args, &str, Vec<String>) = match self {
            CollectCommand::AlohaReturn { args, cameras } => (
                args,
                "aloha-return",
                cameras
                    .iter()
                    .map(|c| match c {
                        Camera::Top => "top".to_string(),
                        Camera::RightWrist => "right_wrist".to_string(),
                    })
                    .collect(),
            ),
            CollectCommand::SquareLong { args, cameras } => (
                args,
                "square-long",
                cameras
                    .iter()
                    .map(|c| match c {
                        SquareCamera::Agentview => "agentview".to_string(),
                        SquareCamera::Robot0EyeInHand => "robot0_eye_in_hand".to_string(),
                    })
                    .collect(),
            ),
        };
        let opts = CollectOptions {
            episodes: a.episodes,
            seed: a.seed,
            noise: a.noise,
            scene: ptpdata_sim::SceneOptions {
                nut_yaw: a.nut_yaw,
                noise: a.noise_mode,
            },
            workers: crate::util::threads(a.workers),
            only_success: a.only_success,
            cameras,
            mode: if a.overwrite {
                WriteMode::Overwrite
            } else {
                WriteMode::CreateNew
            },
        };
        let bar = if a.quiet || a.json {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(a.episodes as u64)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "collect [{bar:30}] {pos}/{len} episodes {msg} {elapsed_precise} ETA {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        let progress = |done: usize, ok: usize| {
            bar.set_position(done as u64);
            bar.set_message(format!("{ok}/{done} successful"));
        };
        let rep: ptpdata_sim::Result<CollectReport> = if task == "aloha-return" {
            collect::<AlohaEnv>(&a.out, &opts, &progress)
        } else {
            collect::<SquareEnv>(&a.out, &opts, &progress)
        };
        bar.finish_and_clear();
        let rep = rep.with_context(|| {
            format!(
                "collection failed; nothing was written to {}",
                a.out.display()
            )
        })?;
        if a.json {
            print_json(&rep)?;
        } else {
            eprintln!(
                "collected {} {task} episodes ({} frames) into {} in {:.1} s ({:.2} s per episode per worker)",
                rep.episodes_written, rep.frames, a.out.display(), rep.seconds, rep.seconds_per_episode
            );
            eprintln!(
                "scripted success: {}/{} = {:.1} %{}",
                rep.successes,
                rep.episodes_run,
                100.0 * rep.success_rate,
                if a.only_success {
                    " (failures dropped)"
                } else {
                    " (failures kept in split \"failed\")"
                }
            );
            eprintln!(
                "memory: the target guessed from the state {} through each episode by leave-one-out nearest neighbour: {:.1} % (chance {:.1} %, {} episodes)",
                rep.memory.at,
                100.0 * rep.memory.nn_accuracy,
                100.0 * rep.memory.chance,
                rep.memory.episodes
            );
            let profile: Vec<String> = rep
                .memory
                .profile
                .iter()
                .map(|(f, a)| format!("{:.0} % in: {:.0} %", 100.0 * f, 100.0 * a))
                .collect();
            eprintln!(
                "        through the episode (the state does tell early and late): {}",
                profile.join(", ")
            );
            let history: Vec<String> = rep
                .memory
                .history
                .iter()
                .map(|h| {
                    format!(
                        "{} apart (spans {} steps): {:.0} %",
                        h.stride,
                        h.span,
                        100.0 * h.nn_accuracy
                    )
                })
                .collect();
            if let Some(h) = rep.memory.history.first() {
                eprintln!(
                    "        from {} states ending halfway (train --subsample), {}",
                    h.n_obs,
                    history.join(", ")
                );
            }
        }
        Ok(0)
    }
}
