//! Installs what the MuJoCo environments need, idempotently, into git-ignored folders:
//! `scripts/setup-venv.sh` makes `<repo>/.venv` with gymnasium 1.4.0 and mujoco 3.17.0 (the
//! parity tests' reference, and the home of the MJCF files the envs load), and this script
//! copies that wheel's `libmujoco.so.3.17.0` into `<repo>/.deps/mujoco` so the Rust side links
//! and runs the very library Gymnasium steps (same binary, so the same floating-point results).
//! mujoco-rs itself is pointed at a committed linker script (see `.cargo/config.toml`) because
//! its build script runs before this one and insists on an existing `libmujoco.so`.

use std::path::{Path, PathBuf};
use std::process::Command;

const LIB: &str = "libmujoco.so.3.17.0";

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let root = manifest.join("../..").canonicalize().unwrap();
    let setup = root.join("scripts/setup-venv.sh");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed={}", setup.display());

    let out = Command::new("bash").arg(&setup).output().unwrap_or_else(|e| {
        panic!("cannot run {}: {e}", setup.display());
    });
    if !out.status.success() {
        panic!(
            "{} failed ({}); the MuJoCo envs need gymnasium 1.4.0 + mujoco 3.17.0 from PyPI:\n{}{}",
            setup.display(),
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let py = root.join(".venv/bin/python");
    let out = Command::new(&py)
        .args([
            "-c",
            "import os, mujoco, gymnasium; \
             print(os.path.dirname(mujoco.__file__)); \
             print(os.path.join(os.path.dirname(gymnasium.__file__), 'envs', 'mujoco', 'assets'))",
        ])
        .output()
        .expect("cannot run .venv/bin/python");
    assert!(out.status.success(), "locating the mujoco package failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    let mujoco_pkg = PathBuf::from(lines.next().unwrap());
    let assets = PathBuf::from(lines.next().unwrap());

    let lib_dir = root.join(".deps/mujoco");
    install_lib(&mujoco_pkg.join(LIB), &lib_dir.join(LIB));
    println!("cargo:rerun-if-changed={}", lib_dir.join(LIB).display());

    // The search path reaches every binary that links this crate (the linker script names the
    // file); rpaths do not propagate, so sim-bridge's build script repeats this one.
    println!("cargo:rustc-link-search=native={}", lib_dir.display());
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    println!("cargo:rustc-env=GPMPC_GYM_ASSETS={}", assets.display());
    println!("cargo:rustc-env=GPMPC_REPO_ROOT={}", root.display());

    let numpy_random_lib = mujoco_pkg.join("../numpy/random/lib/libnpyrandom.a");
    write_ziggurat_tables(&numpy_random_lib);
}

fn bytemuck_bytes(words: &mut [u64]) -> &mut [u8] {
    // SAFETY: u8 has no alignment or validity requirements; the length covers the same memory.
    unsafe { std::slice::from_raw_parts_mut(words.as_mut_ptr().cast::<u8>(), words.len() * 8) }
}

/// numpy's `standard_normal` (HalfCheetah's reset noise) is a 256-layer ziggurat whose tables
/// are constants in numpy's C sources. They are read here from the static library that the
/// numpy wheel installs (`numpy/random/lib/libnpyrandom.a`, BSD-3-Clause, Copyright (c) 2005-2025
/// NumPy Developers) rather than recomputed: recomputing them in f64 would not give numpy's
/// exact bits, and every last bit shows in the draws.
fn write_ziggurat_tables(archive_path: &Path) {
    use object::read::archive::ArchiveFile;
    use object::{Object, ObjectSection, ObjectSymbol};
    let bytes = std::fs::read(archive_path).unwrap_or_else(|e| panic!("cannot read {}: {e}", archive_path.display()));
    let archive = ArchiveFile::parse(&*bytes).expect("libnpyrandom.a is not an archive");
    let mut tables: [Option<Vec<u64>>; 3] = [None, None, None];
    let names = ["ki_double", "wi_double", "fi_double"];
    for member in archive.members() {
        let member = member.unwrap();
        let raw = member.data(&*bytes).unwrap();
        // Archive members sit at 2-byte boundaries; the ELF reader wants 8-byte alignment.
        let mut aligned = vec![0u64; raw.len().div_ceil(8)];
        let data = &mut bytemuck_bytes(&mut aligned)[..raw.len()];
        data.copy_from_slice(raw);
        let data = &*data;
        let obj = match object::File::parse(data) {
            Ok(obj) => obj,
            Err(e) => {
                println!("cargo:warning=skipping archive member: {e}");
                continue;
            }
        };
        for sym in obj.symbols() {
            let Ok(name) = sym.name() else { continue };
            let Some(k) = names.iter().position(|n| *n == name) else { continue };
            let section = obj.section_by_index(sym.section_index().unwrap()).unwrap();
            let sdata = section.data().unwrap();
            let off = (sym.address() - section.address()) as usize;
            let words = (0..256)
                .map(|i| {
                    let b = &sdata[off + 8 * i..off + 8 * i + 8];
                    u64::from_le_bytes(b.try_into().unwrap())
                })
                .collect();
            tables[k] = Some(words);
        }
    }
    let mut src = String::from("// Generated by build.rs from numpy's libnpyrandom.a.\n");
    for (name, table) in names.iter().zip(&tables) {
        let table = table.as_ref().unwrap_or_else(|| panic!("{name} not found in {}", archive_path.display()));
        let ty = if *name == "ki_double" { "u64" } else { "f64" };
        src += &format!("pub(crate) static {}: [{ty}; 256] = [\n", name.to_uppercase());
        for w in table {
            if ty == "u64" {
                src += &format!("    {w:#x},\n");
            } else {
                src += &format!("    f64::from_bits({w:#x}),\n");
            }
        }
        src += "];\n";
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("ziggurat_tables.rs");
    std::fs::write(out, src).unwrap();
}

/// Copies `src` to `dst` unless an identical-size copy is there; via a temporary name so a
/// parallel or interrupted build never sees half a library.
fn install_lib(src: &Path, dst: &Path) {
    let want = std::fs::metadata(src).unwrap_or_else(|e| panic!("{} missing from the mujoco wheel: {e}", src.display())).len();
    if std::fs::metadata(dst).map(|m| m.len() == want).unwrap_or(false) {
        return;
    }
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    let tmp = dst.with_extension(format!("tmp{}", std::process::id()));
    std::fs::copy(src, &tmp).unwrap_or_else(|e| panic!("copy {} failed: {e}", src.display()));
    std::fs::rename(&tmp, dst).unwrap();
}
