//! See build-support/libtorch_rpath.rs; the binary also links MuJoCo (through ptpdata-sim), whose
//! library scripts/setup.sh unpacks into .cache/mujoco/lib: the rpath to it must be on the binary.
mod libtorch {
    include!("../build-support/libtorch_rpath.rs");
    pub fn run() {
        main()
    }
}

fn main() {
    libtorch::run();
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
