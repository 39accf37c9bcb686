//! Damped-least-squares inverse kinematics on a site, for joint-position-actuated arms.
//!
//! The scripted policies think in end-effector poses (above the cube, gripper pointing down) but
//! the robots are driven by joint position targets, as on the real ALOHA. IK runs on a scratch
//! `MjData` (kinematics only), warm-started from the previous solution, so one solve per control
//! step costs a few forward-kinematics passes.

use mujoco_rs::prelude::*;

/// A 3×3 rotation as MuJoCo stores it (row-major; column j is the frame's axis j in world).
pub type Mat3 = [f64; 9];

/// IK problem for one site driven by a set of joints.
pub struct SiteIk {
    /// Site id.
    pub site: usize,
    /// qpos addresses of the driven joints.
    pub qpos: Vec<usize>,
    /// dof addresses of the same joints.
    pub dofs: Vec<usize>,
    /// Joint limits (lo, hi).
    pub limits: Vec<(f64, f64)>,
}

fn col(m: &Mat3, j: usize) -> [f64; 3] {
    [m[j], m[3 + j], m[6 + j]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Solves `a x = b` for a small dense system (Gaussian elimination with partial pivoting).
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for c in 0..n {
        let p = (c..n)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .expect("n > 0");
        a.swap(c, p);
        b.swap(c, p);
        let d = a[c][c];
        if d.abs() < 1e-12 {
            continue;
        }
        let pivot = a[c].clone();
        for r in c + 1..n {
            let f = a[r][c] / d;
            for (x, p) in a[r][c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let s: f64 = (r + 1..n).map(|k| a[r][k] * x[k]).sum();
        x[r] = if a[r][r].abs() < 1e-12 {
            0.0
        } else {
            (b[r] - s) / a[r][r]
        };
    }
    x
}

impl SiteIk {
    /// Joint positions (of the driven joints) that bring the site to `pos` with orientation `rot`,
    /// starting from `q0`; `iters` DLS steps with damping `lambda`.
    pub fn solve<M: mujoco_rs::wrappers::mj_model::traits::ModelType>(
        &self,
        scratch: &mut MjData<M>,
        q0: &[f64],
        pos: [f64; 3],
        rot: &Mat3,
        iters: usize,
    ) -> Vec<f64> {
        let n = self.qpos.len();
        let mut q = q0.to_vec();
        let lambda2 = 1e-4;
        let rot_weight = 0.5;
        for _ in 0..iters {
            {
                let qp = scratch.qpos_mut();
                for (k, &a) in self.qpos.iter().enumerate() {
                    qp[a] = q[k];
                }
            }
            scratch.kinematics();
            scratch.com_pos();
            let p = scratch.site_xpos()[self.site];
            let m: Mat3 = scratch.site_xmat()[self.site];
            let mut e = [0.0f64; 6];
            for i in 0..3 {
                e[i] = pos[i] - p[i];
            }
            // orientation error: ½ Σ axis_i × target_i
            let mut w = [0.0f64; 3];
            for j in 0..3 {
                let c = cross(col(&m, j), col(rot, j));
                for i in 0..3 {
                    w[i] += 0.5 * c[i];
                }
            }
            for i in 0..3 {
                e[3 + i] = rot_weight * w[i];
            }
            if e.iter().map(|x| x * x).sum::<f64>() < 1e-10 {
                break;
            }
            let (jp, jr) = scratch.jac_site(true, true, self.site);
            let nv = jp.len() / 3;
            // J: 6 × n over the driven dofs.
            let mut jm = vec![vec![0.0; n]; 6];
            for (k, &d) in self.dofs.iter().enumerate() {
                for i in 0..3 {
                    jm[i][k] = jp[i * nv + d];
                    jm[3 + i][k] = rot_weight * jr[i * nv + d];
                }
            }
            // dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e
            let mut a = vec![vec![0.0; 6]; 6];
            for r in 0..6 {
                for c in 0..6 {
                    a[r][c] = (0..n).map(|k| jm[r][k] * jm[c][k]).sum::<f64>()
                        + if r == c { lambda2 } else { 0.0 };
                }
            }
            let y = solve(a, e.to_vec());
            for k in 0..n {
                let dq: f64 = (0..6).map(|r| jm[r][k] * y[r]).sum();
                q[k] = (q[k] + dq.clamp(-0.2, 0.2)).clamp(self.limits[k].0, self.limits[k].1);
            }
        }
        q
    }
}

/// The rotation whose columns are the given axes.
pub fn from_axes(x: [f64; 3], y: [f64; 3], z: [f64; 3]) -> Mat3 {
    [x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_systems_solve() {
        let x = solve(vec![vec![2.0, 1.0], vec![1.0, 3.0]], vec![3.0, 5.0]);
        assert!(
            (x[0] - 0.8).abs() < 1e-12 && (x[1] - 1.4).abs() < 1e-12,
            "{x:?}"
        );
    }
}
