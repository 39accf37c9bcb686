//! See build-support/libtorch_mujoco_rpath.rs.
include!("../build-support/libtorch_mujoco_rpath.rs");
