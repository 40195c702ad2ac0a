//! Points the binary at the libpython it was built against (pyenv keeps it outside the
//! loader's default paths) and records that interpreter for creating the venv.
fn main() {
    let cfg = pyo3_build_config::get();
    if let Some(dir) = cfg.lib_dir() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    if let Some(exe) = cfg.executable() {
        println!("cargo:rustc-env=HARNESS_BUILD_PYTHON={exe}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-changed=build.rs");
}
