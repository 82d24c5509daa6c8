//! Bake libtorch's lib directory into the rpath of this crate's binaries,
//! tests, examples and benches, so they run without `LD_LIBRARY_PATH`.
//! torch-sys (`links = "tch"`) reports the directory as `DEP_TCH_LIBTORCH_LIB`.

use std::{env, fs, path::PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let lib = env::var("DEP_TCH_LIBTORCH_LIB")
        .expect("DEP_TCH_LIBTORCH_LIB not set: torch-sys must be a direct dependency");
    // Resolve the repo's .libtorch symlink so binaries keep working when run
    // from elsewhere or when the work tree moves.
    let lib = fs::canonicalize(&lib).unwrap_or_else(|_| PathBuf::from(&lib));
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
}
