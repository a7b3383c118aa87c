// With the `train` feature, torch-sys tells us where libtorch's libraries live; bake that directory
// into the binaries' rpath so `wrizz` and the tests run without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        // A CUDA libtorch: nothing in wrizz calls torch_cuda directly, so under the linker's
        // --as-needed it would be dropped and CUDA would look absent. Keep it.
        if std::path::Path::new(&dir).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
        }
    }
}
