//! The GPU bundle's runner (`scripts/gpu/run.py`) where no GPU is: it must name what is missing
//! and stop with exit 3, and, given a driver and NVIDIA wheels laid out as on a GPU machine (here
//! stand-ins: empty libraries, an `nvidia-smi` that lists one GPU, binaries that print their
//! environment), find every library, put the wheels' folder on the binaries' LD_LIBRARY_PATH and
//! pass its preflight. The real bundle is built and checked by `scripts/gpu-bundle.sh`.

use std::fs;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const NEEDED: [&str; 4] = [
    "libcublas.so.13",
    "libcuda.so.1",
    "libcudart.so.13",
    "libcurand.so.10",
];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn write_exe(path: &Path, text: &str) {
    fs::write(path, text).unwrap();
    fs::set_permissions(path, fs::Permissions::from_mode(0o755)).unwrap();
}

/// A bundle with the real runner, a BUILD.json naming NEEDED, and stand-in binaries.
fn bundle(dir: &Path) -> PathBuf {
    let b = dir.join("bundle");
    fs::create_dir_all(b.join("bin")).unwrap();
    fs::copy(repo().join("scripts/gpu/run.py"), b.join("run.py")).unwrap();
    let build = serde_json::json!({
        "commit": "test", "built": "now", "nvcc": "13.0", "cuda_major": "13",
        "cudarc_cuda_version": 13000, "compute_cap": ["sm_90"], "ptx_isa": ["9.0"],
        "needed": NEEDED,
    });
    fs::write(b.join("BUILD.json"), build.to_string()).unwrap();
    let seen = dir.join("seen-ld-library-path");
    for bin in ["navheads", "navheads-bench"] {
        write_exe(
            &b.join("bin").join(bin),
            &format!(
                "#!/bin/sh\necho \"$LD_LIBRARY_PATH\" > {}\necho {bin} 0.1.0\n",
                seen.display()
            ),
        );
    }
    b
}

/// python3 with a clean environment: PATH holds only `path_dirs` and the system's bin folders.
fn run(bundle: &Path, path_dirs: &[&Path], args: &[&str]) -> Output {
    let mut path: Vec<String> = path_dirs.iter().map(|d| d.display().to_string()).collect();
    path.extend(["/usr/bin".into(), "/bin".into()]);
    Command::new("python3")
        .arg(bundle.join("run.py"))
        .args(["--preflight", "--report"])
        .arg(bundle.join("report.json"))
        .args(args)
        .env_clear()
        .env("PATH", path.join(":"))
        .output()
        .expect("python3 runs")
}

#[test]
fn without_a_gpu_the_runner_names_what_is_missing_and_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let b = bundle(dir.path());
    let out = run(&b, &[], &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{stdout}\n{stderr}");
    if which_nvidia_smi().is_none() {
        assert!(stderr.contains("nvidia-smi"), "{stderr}");
    }
    for lib in ["libcublas.so.13", "libcurand.so.10", "libcudart.so.13"] {
        assert!(stdout.contains(&format!("{lib}: NOT FOUND")), "{stdout}");
        assert!(stderr.contains(lib), "{stderr}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(b.join("report.json")).unwrap()).unwrap();
    assert!(
        report["sections"]["preflight"]["error"]
            .as_str()
            .unwrap()
            .contains("libcublas.so.13")
    );
}

#[test]
fn with_a_driver_and_the_wheels_the_runner_finds_each_library() {
    let dir = tempfile::tempdir().unwrap();
    let b = bundle(dir.path());
    // The wheels' layout (site-packages/nvidia/cu13/lib) in a folder put on the runner's
    // Python path; the driver's library in a folder of its own; a one-GPU nvidia-smi.
    let site = dir.path().join("site");
    let wheels = site.join("nvidia/cu13/lib");
    let driver = dir.path().join("driver");
    let tools = dir.path().join("tools");
    for d in [&wheels, &driver, &tools] {
        fs::create_dir_all(d).unwrap();
    }
    for lib in NEEDED.iter().filter(|l| **l != "libcuda.so.1") {
        fs::write(wheels.join(lib), b"").unwrap();
    }
    fs::write(driver.join("libcuda.so.1"), b"").unwrap();
    write_exe(
        &tools.join("nvidia-smi"),
        "#!/bin/sh\necho 'NVIDIA H100 80GB HBM3, 81559 MiB, 580.65.06, 9.0'\n",
    );
    let python = tools.join("python3-with-wheels");
    write_exe(
        &python,
        &format!(
            "#!/bin/sh\nPYTHONPATH={} exec python3 \"$@\"\n",
            site.display()
        ),
    );
    let out = run(
        &b,
        &[&tools],
        &[
            "--python",
            python.to_str().unwrap(),
            "--driver-lib-dir",
            driver.to_str().unwrap(),
        ],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for lib in NEEDED {
        assert!(!stdout.contains(&format!("{lib}: NOT FOUND")), "{stdout}");
    }
    assert!(stdout.contains("NVIDIA H100"), "{stdout}");
    let seen = fs::read_to_string(dir.path().join("seen-ld-library-path")).unwrap();
    assert!(
        seen.split(':').any(|d| Path::new(d.trim()) == wheels),
        "{seen}"
    );
}

fn which_nvidia_smi() -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("nvidia-smi"))
            .find(|f| f.exists())
    })
}
