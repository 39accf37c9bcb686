// The build script of the crates whose binaries (tests included) link both libtorch and MuJoCo
// (through ptpdata-sim): the CLI, the experiment and the benchmarks. See libtorch_rpath.rs for
// the first; MuJoCo's library scripts/setup.sh unpacks into .cache/mujoco/lib, and the rpath to it
// must be on the binary itself.
mod libtorch {
    include!("libtorch_rpath.rs");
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
