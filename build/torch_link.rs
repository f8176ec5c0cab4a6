// Shared by the build scripts of every package that links libtorch
// (`include!`d): gives its binaries and test executables an rpath to the
// libtorch that tch was built against, so they run without LD_LIBRARY_PATH.
//
// libtorch_cuda is loaded at run time instead of linked (see
// `qnet::device`): the PyPI build's CUDA library needs CUDA libraries that a
// CPU-only machine does not have, and a linked-in dependency that cannot be
// loaded would stop the program from starting at all.
fn emit_torch_link_args() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let Ok(libtorch) = std::env::var("LIBTORCH") else {
        println!("cargo:warning=LIBTORCH is not set; run scripts/setup-libtorch.sh (make does)");
        return;
    };
    let lib = std::path::Path::new(&libtorch).join("lib");
    let lib = lib.canonicalize().unwrap_or(lib);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo:rustc-env=SAFEPICKING_LIBTORCH_LIB={}", lib.display());
}
