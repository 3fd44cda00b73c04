//! The committed C header is exactly what the pinned cbindgen generates from src/capi, and its
//! version macros are Cargo.toml's. `OSIS_BLESS=1 cargo test --test header` rewrites it.

use std::path::Path;

fn generate() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut config =
        cbindgen::Config::from_file(root.join("cbindgen.toml")).expect("cbindgen.toml parses");
    let (major, minor, patch) = (
        env!("CARGO_PKG_VERSION_MAJOR"),
        env!("CARGO_PKG_VERSION_MINOR"),
        env!("CARGO_PKG_VERSION_PATCH"),
    );
    let packed = (major.parse::<u32>().unwrap() << 16)
        | (minor.parse::<u32>().unwrap() << 8)
        | patch.parse::<u32>().unwrap();
    config.after_includes = Some(format!(
        "\n#define OSIS_VERSION_MAJOR {major}\n#define OSIS_VERSION_MINOR {minor}\n#define OSIS_VERSION_PATCH {patch}\n\
         #define OSIS_VERSION_STRING \"{}\"\n\
         /** (MAJOR << 16) | (MINOR << 8) | PATCH */\n#define OSIS_VERSION_NUMBER 0x{packed:06x}\n",
        env!("CARGO_PKG_VERSION")
    ));
    let mut out = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        // cbindgen follows the `mod` declarations of src/capi/mod.rs.
        .with_src(root.join("src/capi/mod.rs"))
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn committed_header_matches_cbindgen() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("include/osis.h");
    let generated = generate();
    if std::env::var_os("OSIS_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "include/osis.h differs from what cbindgen generates; run `OSIS_BLESS=1 cargo test --test header` and commit it"
    );
}

#[test]
fn header_version_macros_are_cargo_versions() {
    let h = generate();
    let pkg = env!("CARGO_PKG_VERSION");
    assert!(h.contains(&format!("#define OSIS_VERSION_STRING \"{pkg}\"")));
    assert!(h.contains(&format!(
        "#define OSIS_VERSION_MAJOR {}",
        env!("CARGO_PKG_VERSION_MAJOR")
    )));
    let p: Vec<u32> = pkg.split('.').map(|x| x.parse().unwrap()).collect();
    assert!(h.contains(&format!(
        "#define OSIS_VERSION_NUMBER 0x{:06x}",
        (p[0] << 16) | (p[1] << 8) | p[2]
    )));
}
