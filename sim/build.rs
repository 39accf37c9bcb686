//! Embeds an rpath to the MuJoCo library that scripts/setup.sh unpacked from the PyPI wheel, and
//! the path of the assets it extracted, so that nothing needs LD_LIBRARY_PATH or a working
//! directory at run time.
fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        let assets = std::path::Path::new(&dir).join("../assets");
        println!("cargo:rustc-env=PTPDATA_SIM_ASSETS={}", assets.display());
    } else {
        println!("cargo:rustc-env=PTPDATA_SIM_ASSETS=.cache/mujoco/assets");
    }
}
