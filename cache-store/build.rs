//! See build-support/libtorch_rpath.rs.
include!("../build-support/libtorch_rpath.rs");
