//! Points the binary at the libpython it was built against (pyenv keeps it outside the
//! loader's default paths), records that interpreter for creating the venv, and lists the
//! built-in simulator's files for embedding.

use std::path::{Path, PathBuf};

/// Every `.py` and `.json` file under `dir`, relative to it, sorted.
fn package_files(dir: &Path, rel: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .expect("the simulator package directory")
        .map(|e| e.expect("a directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        let name = p.file_name().expect("a file name").to_owned();
        if p.is_dir() {
            if name != "__pycache__" {
                package_files(&p, &rel.join(&name), out);
            }
        } else if p.extension().is_some_and(|x| x == "py" || x == "json") {
            out.push(rel.join(&name));
        }
    }
}

fn main() {
    let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/env/python/vima_sim");
    let mut files = Vec::new();
    package_files(&sim, Path::new(""), &mut files);
    let mut code =
        String::from("/// The built-in simulator's files (path in the package, contents).\n");
    code += "const PACKAGE: &[(&str, &str)] = &[\n";
    for f in &files {
        let rel = f.to_str().expect("a UTF-8 path");
        let abs = sim.join(f);
        code += &format!(
            "    ({rel:?}, include_str!({:?})),\n",
            abs.to_str().expect("UTF-8")
        );
    }
    code += "];\n";
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR")).join("vima_sim_files.rs");
    std::fs::write(out, code).expect("write the file listing");
    println!("cargo:rerun-if-changed=src/env/python/vima_sim");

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
