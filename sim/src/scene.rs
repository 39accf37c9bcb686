//! What every scene does the same way: checking that the unpacked assets are there, looking up
//! named objects, and rendering its cameras headless.

use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::ik::SiteIk;
use crate::{Error, Result};

/// Fails with [`Error::Assets`] naming the first of `files` (under `dir`) that is missing.
pub(crate) fn require(dir: &Path, files: &[&str], what: &str) -> Result<()> {
    match files.iter().map(|f| dir.join(f)).find(|p| !p.is_file()) {
        Some(path) => Err(Error::Assets {
            path,
            what: what.into(),
        }),
        None => Ok(()),
    }
}

/// The id of the `kind` (`k` in messages) named `name` in `task`'s model.
pub(crate) fn id(
    task: &'static str,
    model: &MjModel,
    kind: MjtObjBase,
    k: &'static str,
    name: &str,
) -> Result<usize> {
    model.name_to_id(kind, name).ok_or_else(|| Error::Missing {
        task,
        kind: k,
        name: name.to_string(),
    })
}

/// An arm driven through IK: each `(joint, actuator)` pair resolved once — the joints' qpos and
/// dof addresses and ranges for [`SiteIk`] on `site`, and the actuators' ids in the same order.
pub(crate) fn arm(
    task: &'static str,
    model: &MjModel,
    joints: impl IntoIterator<Item = (String, String)>,
    site: &str,
) -> Result<(SiteIk, Vec<usize>)> {
    let mut ik = SiteIk {
        site: id(task, model, MjtObjBase::mjOBJ_SITE, "site", site)?,
        qpos: Vec::new(),
        dofs: Vec::new(),
        limits: Vec::new(),
    };
    let mut ctrl = Vec::new();
    for (joint, actuator) in joints {
        let jid = id(task, model, MjtObjBase::mjOBJ_JOINT, "joint", &joint)?;
        ik.qpos.push(model.jnt_qposadr()[jid] as usize);
        ik.dofs.push(model.jnt_dofadr()[jid] as usize);
        let r = model.jnt_range()[jid];
        ik.limits.push((r[0], r[1]));
        ctrl.push(id(
            task,
            model,
            MjtObjBase::mjOBJ_ACTUATOR,
            "actuator",
            &actuator,
        )?);
    }
    Ok((ik, ctrl))
}

/// Named fixed cameras rendered offscreen at `side × side` (none: no EGL context at all).
pub(crate) struct Cameras {
    renderer: Option<MjRenderer>,
    cams: Vec<(String, usize)>,
}

impl Cameras {
    /// Looks `names` up in `model`; `hide_sites` turns off every site group (markers that are
    /// debug drawings in the model's own renders).
    pub(crate) fn new(
        task: &'static str,
        model: &MjModel,
        names: &[&str],
        side: usize,
        hide_sites: bool,
    ) -> Result<Cameras> {
        let cams = names
            .iter()
            .map(|c| {
                Ok((
                    c.to_string(),
                    id(task, model, MjtObjBase::mjOBJ_CAMERA, "camera", c)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let renderer = if cams.is_empty() {
            None
        } else {
            let mut r = MjRenderer::builder()
                .width(side as u32)
                .height(side as u32)
                .rgb(true)
                .depth(false)
                .build(model)
                .map_err(|e| Error::Render(e.to_string()))?;
            if hide_sites {
                r.opts_mut().sitegroup = [0; 6];
            }
            Some(r)
        };
        Ok(Cameras { renderer, cams })
    }

    /// Cameras rendered.
    pub(crate) fn len(&self) -> usize {
        self.cams.len()
    }

    /// One RGB frame (HWC, top row first) per camera, named `observation.images.<camera>`.
    pub(crate) fn render<M: mujoco_rs::wrappers::mj_model::traits::ModelType>(
        &mut self,
        data: &mut MjData<M>,
    ) -> Result<Vec<(String, Vec<u8>)>> {
        let Some(r) = &mut self.renderer else {
            return Ok(Vec::new());
        };
        let mut images = Vec::with_capacity(self.cams.len());
        for (name, cam) in &self.cams {
            r.set_camera(MjvCamera::new_fixed(*cam));
            r.sync_data(data)
                .map_err(|e| Error::Render(e.to_string()))?;
            r.render().map_err(|e| Error::Render(e.to_string()))?;
            let px = r
                .rgb_flat()
                .ok_or_else(|| Error::Render("no RGB buffer".into()))?;
            images.push((format!("observation.images.{name}"), px.to_vec()));
        }
        Ok(images)
    }
}
