// Shared build script of the crates whose binaries or tests link libtorch (`include!`d by their
// build.rs): embeds an rpath to $LIBTORCH/lib (set by .cargo/config.toml to the copy that
// scripts/setup.sh fetches), so the binaries run without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(dir) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}/lib");
    }
}
