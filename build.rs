//! Give the shared library a soname, so that binaries link against an ABI version
//! (`libosis.so.0.1` for 0.1.x: before 1.0 every minor release may change the ABI).

fn main() {
    let major = std::env::var("CARGO_PKG_VERSION_MAJOR").expect("set by cargo");
    let minor = std::env::var("CARGO_PKG_VERSION_MINOR").expect("set by cargo");
    let abi = if major == "0" {
        format!("0.{minor}")
    } else {
        major
    };
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libosis.so.{abi}");
    }
    println!("cargo:rerun-if-changed=build.rs");
}
