#!/usr/bin/env python3
"""The GPU check, run from a bundle that scripts/gpu-bundle.sh built: no cargo, no network.

    ./run.sh                      # the whole check, one JSON report (default $OUT/gpu-report.json)
    ./run.sh --preflight          # only find the GPU and the libraries, then stop
    ./run.sh --budget-s 450 --work /tmp/navheads-gpu --report r.json

Sections, in the order they run (each gets what is left of the time budget, and the report is
rewritten after each, so a run cut short still leaves what it measured):

  preflight   the GPU (nvidia-smi), each library the binaries need, found in the driver's folders
              or in the NVIDIA wheels of this Python environment, and the binaries starting;
  parity      transformers on this GPU (f32, deterministic, TF32 off) computes the parity
              reference from the bundle's fixture; the CUDA build's parity tests run against it and
              against the CPU reference the repository commits (f32, bf16, f16 and q8_0 cases);
  checkpoint  a NaVILA-8B-shaped checkpoint written here (random weights, 16 GB of bf16);
  step        one 8-frame step at 8B shapes by stage (vision, prefill, decode), bf16;
  batch       8B steps of 1, 4, 16 and 32 robots batched against one by one;
  overhead    the cached step (7 cached frames + 1 new) with and without taps + detector;
  step_q8_0   the same step with the LLM's decoder blocks in Q8_0, and its peak memory.

Peak GPU memory per section is nvidia-smi's memory.used sampled every 0.2 s, less what was in
use before the section started. Exit status: 0 when every section ran, 1 when one failed or ran
out of time, 2 on bad arguments, 3 when no GPU is usable or a library is missing (the message
names it).
"""

import argparse
import glob
import hashlib
import json
import lzma
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if not (HERE / "BUILD.json").exists():
    sys.exit(f"gpu-check: {HERE} is not a bundle (no BUILD.json): scripts/gpu-bundle.sh builds one")
BUILD = json.loads((HERE / "BUILD.json").read_text())
DRIVER_DIRS = [
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/nvidia/lib64",
    "/usr/local/cuda/compat",
    "/lib/x86_64-linux-gnu",
]


class Unusable(Exception):
    """No GPU, or a library the binaries need is nowhere to be found."""


def say(msg):
    print(f"[gpu-check {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def site_dirs(python):
    code = "import json, site, sys; print(json.dumps(site.getsitepackages() + [site.getusersitepackages()] + sys.path))"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        raise Unusable(f"{python} does not run: {out.stderr.strip()[-300:]}")
    return [d for d in dict.fromkeys(json.loads(out.stdout)) if d and os.path.isdir(d)]


def ldconfig_paths():
    try:
        out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    found = {}
    for line in out.splitlines():
        if "=>" in line:
            name, path = line.split("=>", 1)
            found.setdefault(name.strip().split(" ")[0], path.strip())
    return found


def find_libraries(python, driver_dirs):
    """Where each NEEDED library of the binaries is: {soname: path or None}, plus the folders to
    put on LD_LIBRARY_PATH. libcuda comes with the driver; the others from NVIDIA's wheels."""
    wheel_dirs = []
    for d in site_dirs(python):
        wheel_dirs += sorted(glob.glob(os.path.join(d, "nvidia", "*", "lib")))
        wheel_dirs += sorted(glob.glob(os.path.join(d, "nvidia", "*", "*", "lib")))
    cache = ldconfig_paths()
    found, dirs = {}, []
    for soname in BUILD["needed"]:
        hit = None
        for d in wheel_dirs + driver_dirs + DRIVER_DIRS:
            if os.path.exists(os.path.join(d, soname)):
                hit = os.path.join(d, soname)
                break
        if hit is None and soname in cache:
            hit = cache[soname]
        found[soname] = hit
        if hit and os.path.dirname(hit) not in dirs and os.path.dirname(hit) in wheel_dirs + driver_dirs:
            dirs.append(os.path.dirname(hit))
    return found, dirs


def gpus():
    smi = shutil.which("nvidia-smi")
    if smi is None:
        raise Unusable("no NVIDIA GPU: nvidia-smi is not on PATH (no driver installed here)")
    out = subprocess.run(
        [smi, "--query-gpu=name,memory.total,driver_version,compute_cap", "--format=csv,noheader"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    rows = [r.strip() for r in out.stdout.splitlines() if r.strip()]
    if out.returncode != 0 or not rows:
        raise Unusable(f"no NVIDIA GPU: nvidia-smi lists none ({(out.stderr or out.stdout).strip()[-300:]})")
    return rows


def memory_used_mib():
    out = subprocess.run(
        ["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits", "-i", "0"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return int(out.stdout.strip().splitlines()[0])


class PeakMemory:
    """Samples the GPU's memory in use while a section runs."""

    def __init__(self):
        self.base = memory_used_mib()
        self.peak = self.base
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.sample, daemon=True)
        self.thread.start()

    def sample(self):
        while not self.stop.wait(0.2):
            try:
                self.peak = max(self.peak, memory_used_mib())
            except (OSError, subprocess.SubprocessError, ValueError, IndexError):
                pass

    def done(self):
        self.stop.set()
        self.thread.join()
        return {"peak_mib": self.peak, "before_mib": self.base, "peak_over_before_mib": self.peak - self.base}


class Check:
    def __init__(self, args):
        self.args = args
        self.start = time.monotonic()
        self.deadline = self.start + args.budget_s
        self.work = Path(args.work)
        self.logs = Path(args.report).with_suffix(".logs")
        self.env = dict(os.environ)
        self.bin = HERE / "bin"
        self.gpu = args.device == "cuda"
        self.report = {
            "bundle": {k: BUILD[k] for k in ("commit", "built", "nvcc", "ptx_isa", "compute_cap", "cudarc_cuda_version")},
            "budget_s": args.budget_s,
            "sections": {},
        }
        self.failed = False

    def save(self):
        self.report["elapsed_s"] = round(time.monotonic() - self.start, 1)
        Path(self.args.report).write_text(json.dumps(self.report, indent=2) + "\n")

    def left(self):
        return self.deadline - time.monotonic()

    def run(self, name, cmd, cap_s, env=None, stdout_json=False, memory=False):
        """Runs one command of a section with what is left of the budget; returns (ok, stdout)."""
        timeout = min(cap_s, self.left() - 5)
        if timeout < 10:
            return False, f"skipped: {self.left():.0f} s of the budget left"
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        say(f"{name}: {' '.join(str(c) for c in cmd)} (up to {timeout:.0f} s)")
        peak = PeakMemory() if memory and self.gpu else None
        t0 = time.monotonic()
        try:
            out = subprocess.run(
                [str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=env or self.env
            )
            code, stdout, stderr = out.returncode, out.stdout, out.stderr
        except subprocess.TimeoutExpired as e:
            code, stdout, stderr = "timeout", e.stdout or "", e.stderr or ""
            stdout = stdout.decode() if isinstance(stdout, bytes) else stdout
            stderr = stderr.decode() if isinstance(stderr, bytes) else stderr
        wall = round(time.monotonic() - t0, 1)
        log.write_text(f"$ {cmd}\n--- stdout\n{stdout}\n--- stderr\n{stderr}\n--- exit {code}, {wall} s\n")
        entry = {"exit": code, "wall_s": wall, "log": str(log)}
        if peak:
            entry["gpu_memory"] = peak.done()
        if code != 0:
            entry["stderr_tail"] = stderr.strip()[-1500:]
        self.report["sections"].setdefault(name, {}).update(entry)
        if stdout_json and code == 0:
            try:
                self.report["sections"][name]["result"] = json.loads(stdout)
            except json.JSONDecodeError as e:
                self.report["sections"][name]["result_error"] = f"not JSON: {e}"
                code = "bad-json"
        if code != 0:
            self.failed = True
        self.save()
        return code == 0, stdout

    def preflight(self):
        found, dirs = find_libraries(self.args.python, self.args.driver_lib_dir)
        section = self.report["sections"]["preflight"] = {"python": self.args.python, "libraries": found}
        for soname, path in found.items():
            say(f"  {soname}: {path or 'NOT FOUND'}")
        problems = []
        if self.gpu:
            try:
                section["gpus"] = gpus()
            except Unusable as e:
                problems.append(str(e))
        else:
            section["gpus"] = ["none: --device cpu, a dry run of the runner"]
        missing = [s for s, p in found.items() if p is None] if self.gpu else []
        if "libcuda.so.1" in missing:
            problems.append("libcuda.so.1 not found: it comes with the NVIDIA driver")
        wheels = [s for s in missing if s != "libcuda.so.1"]
        if wheels:
            problems.append(
                f"{', '.join(wheels)} not found: install NVIDIA's CUDA {BUILD['cuda_major']} wheels "
                f"(nvidia-cublas, nvidia-curand, nvidia-cuda-runtime) into {self.args.python}'s environment"
            )
        if problems:
            raise Unusable("; ".join(problems))
        self.env["LD_LIBRARY_PATH"] = ":".join(dirs + [p for p in [os.environ.get("LD_LIBRARY_PATH")] if p])
        self.env["NAVHEADS_LLAMA3_TOKENIZER"] = str(HERE / "llama3-tokenizer.json")
        self.env.setdefault("RAYON_NUM_THREADS", str(os.cpu_count() or 1))
        self.unpack()
        for b in ("navheads", "navheads-bench"):
            out = subprocess.run([self.bin / b, "--version"], capture_output=True, text=True, env=self.env, timeout=60)
            if out.returncode != 0:
                raise Unusable(f"bin/{b} does not start: {out.stderr.strip()[-500:]}")
        self.save()

    def unpack(self):
        """The bundle's binaries are xz-compressed: unpacked once into the scratch folder, checked
        against the sha256 the build recorded."""
        packed = sorted((HERE / "bin").glob("*.xz"))
        if not packed:
            return
        self.bin = self.work / "bin"
        self.bin.mkdir(parents=True, exist_ok=True)
        for xz in packed:
            name = xz.name.removesuffix(".xz")
            want = BUILD.get("binaries_sha256", {}).get(name)
            out = self.bin / name
            if not (out.exists() and want and sha256(out) == want):
                with lzma.open(xz) as src, open(out, "wb") as dst:
                    shutil.copyfileobj(src, dst)
                out.chmod(0o755)
            if want and sha256(out) != want:
                raise Unusable(f"bin/{xz.name} unpacks to a file whose sha256 is not the build's")

    def parity(self):
        ref = self.work / f"parity-{self.args.device}"
        py = self.args.python
        instruction = json.loads((HERE / "parity" / "expected.json").read_text())["instruction"]
        env = dict(self.env, PYTHONDONTWRITEBYTECODE="1")
        ok, _ = self.run(
            "parity_reference",
            [py, HERE / "reference" / "make_parity_fixture.py", "--device", self.args.device, "--out", ref, "--instruction", instruction],
            180,
            env=env,
        )
        if ok:
            ok, _ = self.run(
                "parity_reference_constrained",
                [py, HERE / "reference" / "make_constrained_fixture.py", "--device", self.args.device, "--dir", ref],
                120,
                env=env,
            )
        section = self.report["sections"].setdefault("parity", {})
        if ok:
            section["reference_inputs_identical"] = same_inputs(HERE / "parity", ref)
            section["device_reference_vs_committed_reference"] = compare_references(py, HERE / "parity", ref, env)
        for which, fixture in (("against_transformers_on_this_device", ref if ok else None), ("against_committed_cpu_reference", HERE / "parity")):
            if fixture is None:
                section[which] = "skipped: the reference on this device was not computed"
                continue
            env_t = dict(self.env, NAVHEADS_TEST_DEVICE=self.args.device, NAVHEADS_PARITY_FIXTURE=str(fixture))
            _, out = self.run(f"parity_tests_{which}", [self.bin / "navheads-model-tests", "parity_tests", "--test-threads", "1"], 240, env=env_t)
            section[which] = [l for l in out.splitlines() if l.startswith("test ") or "test result" in l]
        self.save()

    def checkpoint(self):
        ckpt = self.work / self.args.preset
        if (ckpt / "llm" / "model.safetensors.index.json").exists():
            self.report["sections"]["checkpoint"] = {"reused": str(ckpt)}
            return ckpt
        ok, _ = self.run(
            "checkpoint",
            [self.bin / "navheads", "make-tiny", "--preset", self.args.preset, "--tokenizer", HERE / "llama3-tokenizer.json", "--out", ckpt],
            240,
        )
        return ckpt if ok else None

    def benches(self, ckpt):
        bench = self.bin / "navheads-bench"
        common = ["--model", ckpt, "--device", self.args.device, "--json"]
        runs = str(self.args.runs)
        self.run("step", [bench, "step", *common, "--dtype", "bf16", "--runs", runs], 150, stdout_json=True, memory=True)
        self.run("batch", [bench, "batch", *common, "--dtype", "bf16", "--robots", self.args.robots, "--runs", "2"], 180, stdout_json=True, memory=True)
        # The overhead's interval needs pairs: 4 per step run (20 by default, the bench's own default).
        self.run("overhead", [bench, "overhead", *common, "--dtype", "bf16", "--runs", str(max(2, 4 * self.args.runs))], 120, stdout_json=True, memory=True)
        self.run("step_q8_0", [bench, "step", *common, "--dtype", "q8_0", "--runs", "3"], 150, stdout_json=True, memory=True)


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def same_inputs(ours, theirs):
    """The GPU reference must be computed on the same checkpoint and frames as the committed one."""
    def digest(root):
        h = {}
        for p in sorted(Path(root).rglob("*")):
            rel = p.relative_to(root)
            if p.is_file() and (rel.parts[0] in ("checkpoint", "images")):
                h[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
        return h

    a, b = digest(ours), digest(theirs)
    return {"identical": a == b, "files": len(a), "differing": sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))}


def compare_references(python, cpu, gpu, env):
    """Largest |GPU − CPU| of transformers' own outputs: how far the two references are apart."""
    code = (
        "import json, sys\n"
        "from safetensors.torch import load_file\n"
        "a, b = load_file(sys.argv[1]), load_file(sys.argv[2])\n"
        "print(json.dumps({k: float((a[k].double() - b[k].double()).abs().max()) for k in sorted(a) if k in b}))\n"
    )
    out = subprocess.run(
        [python, "-c", code, Path(cpu) / "expected.safetensors", Path(gpu) / "expected.safetensors"],
        capture_output=True, text=True, env=env, timeout=120,
    )
    return json.loads(out.stdout) if out.returncode == 0 else f"error: {out.stderr.strip()[-300:]}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_report = Path(os.environ["OUT"]) / "gpu-report.json" if os.environ.get("OUT") else Path("gpu-report.json")
    ap.add_argument("--report", type=Path, default=default_report, help="the JSON written (default: $OUT/gpu-report.json, else ./gpu-report.json)")
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "navheads-gpu"), help="scratch folder: the 8B checkpoint (16 GB) and the GPU reference")
    ap.add_argument("--python", default=sys.executable, help="the Python whose NVIDIA wheels, torch and transformers are used (default: this one)")
    ap.add_argument("--budget-s", type=float, default=450, help="stop starting new work after this many seconds (default 450: the check fits 8 minutes)")
    ap.add_argument("--runs", type=int, default=5, help="measured runs of the step and overhead benches (default 5)")
    ap.add_argument("--robots", default="1,4,16,32", help="robot counts of the batch bench (default 1,4,16,32)")
    ap.add_argument("--driver-lib-dir", action="append", default=[], metavar="DIR", help="a folder holding the driver's libcuda.so.1 where it is not in the usual places (repeatable)")
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda", help="cpu: a dry run of the whole check on the CPU with CPU binaries, to test the runner (its figures are not GPU figures)")
    ap.add_argument("--preset", choices=["navila-8b", "small"], default="navila-8b", help="the checkpoint the benches run (small: for a dry run)")
    ap.add_argument("--preflight", action="store_true", help="find the GPU and the libraries, then stop")
    args = ap.parse_args()
    if args.budget_s <= 0 or args.runs <= 0:
        ap.error("--budget-s and --runs must be positive")
    args.report.parent.mkdir(parents=True, exist_ok=True)
    check = Check(args)
    try:
        check.preflight()
    except Unusable as e:
        check.report["sections"].setdefault("preflight", {})["error"] = str(e)
        check.save()
        print(f"gpu-check: {e}", file=sys.stderr)
        return 3
    say(f"preflight ok: {check.report['sections']['preflight']['gpus']}")
    if args.preflight:
        return 0
    check.work.mkdir(parents=True, exist_ok=True)
    check.parity()
    ckpt = check.checkpoint()
    if ckpt is not None:
        check.benches(ckpt)
    check.save()
    say(f"report: {args.report} ({check.report['elapsed_s']} s)")
    return 1 if check.failed else 0


if __name__ == "__main__":
    sys.exit(main())
