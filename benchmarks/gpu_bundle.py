"""Build the offline bundle that brings MuJoCo Warp training to a machine with no package registry.

The GPU machine (Python 3.12, torch with CUDA, numpy, h5py, typer, rich, tensorboard, onnx,
scipy, ... but no MuJoCo, Warp, rsl-rl or example-robot-data) gets, as pieces that the device
tool carries over several runs:

- the wheels training and evaluation import (``BundleCfg.wheels``, downloaded here for the target
  Python with ``pip download --no-deps``), whole files checked by sha256;
- the G1 description only (the URDF and the meshes it names, 14.5 MB of the 131 MB
  example-robot-data wheel), as ``g1_description.tar.xz``, found there through
  STUBBORN_G1_DESCRIPTION;
- the bundled sample as a motion library (``sample.h5``, retargeted here: the retargeter's IK
  libraries are not part of the bundle).

Files larger than a run's share are split into pieces; pieces are packed into run folders
``OUT/<tag>/run1 ...`` of at most ``run_mib`` each (64 MiB per run, less the working tree, which
travels too), each with a copy of ``manifest.json`` (sha256 and size of every piece and whole
file, the target Python, platform and CUDA). Carry ``gpu_bundle/cp312/runK`` in run K;
benchmarks/gpu_install.py joins and installs them there.

Usage: python benchmarks/gpu_bundle.py [--python 3.12] [--out gpu_bundle] [--run-mib N]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from stubborn.motionlib.robot.config import DESCRIPTION_ENV, load_robot_config

from gpu_install import sha256_file

REPO = Path(__file__).resolve().parent.parent
MIB = 1 << 20
RUN_LIMIT_MIB = 64  # what one device-tool run carries: the working tree and the carried paths

# What `stubborn train` / `stubborn eval` import that the GPU machine lacks (and their own needs,
# less what that machine has: torch, numpy, tensorboard, onnx, typer, ... and their dependencies).
WHEELS = (
    "mujoco==4.0.1",  # mujoco's __init__ only; the bindings are mujoco-core
    "mujoco-core==4.0.1",
    "mujoco-warp==4.0.0",
    "warp-lang==1.20.1",  # the newest mujoco-warp 4.0.0 accepts (>=1.15); 1.15.0 is larger
    "rsl-rl-lib==5.5.1",
    "tensordict==0.15.7",
    "pyvers==0.2.3",  # tensordict
    "gitpython==3.2.1",  # rsl-rl imports git at start
    "gitdb==4.0.12",
    "smmap==5.0.3",
    "cloudpickle==3.1.3",  # tensordict; left out there when that version is installed
)

# Requirements of those wheels that training and evaluation never import, and why (checked by
# tests/benchmarks/test_gpu_bundle.py: `stubborn train` and `eval` run without them).
NOT_NEEDED = {
    "glfw": "MuJoCo's windowed rendering (MUJOCO_GL=glfw)",
    "pyopengl": "MuJoCo's offscreen rendering (play, --render); mujoco imports without it",
    "mujoco-studio": "MuJoCo's browser viewer",
    "etils": "mujoco-warp's viewer, recorder and command line",
    "onnxscript": "ONNX export (stubborn export); the GPU machine has it anyway",
}

PLATFORMS = (
    "manylinux_2_28_x86_64",
    "manylinux_2_27_x86_64",
    "manylinux_2_17_x86_64",
    "manylinux2014_x86_64",
)


@dataclass
class BundleCfg:
    python: str = "3.12"  # the GPU machine's Python
    out: Path = REPO / "gpu_bundle"
    run_mib: float | None = None  # pieces per run; None: 64 MiB less the working tree, less margin
    margin_mib: float = 2.0  # room for files the working tree gains before the run
    wheels: tuple[str, ...] = WHEELS
    not_needed: dict[str, str] = field(default_factory=lambda: dict(NOT_NEEDED))
    platforms: tuple[str, ...] = PLATFORMS
    library: Path | None = None  # a motion library to send instead of retargeting the sample

    @property
    def tag(self) -> str:
        return "cp" + self.python.replace(".", "")


def working_tree_bytes() -> int:
    """Bytes of what the device tool sends besides the carried paths: tracked + untracked-not-ignored."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout
    return sum(
        (REPO / n).stat().st_size for n in out.decode().split("\0") if n and (REPO / n).is_file()
    )


def download_wheels(cfg: BundleCfg, dest: Path) -> list[Path]:
    dest.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:"]
    cmd += ["--python-version", cfg.python, "--implementation", "cp", "--dest", str(dest)]
    for plat in cfg.platforms:
        cmd += ["--platform", plat]
    subprocess.run([*cmd, *cfg.wheels], check=True)
    found = []
    for spec in cfg.wheels:
        name, version = spec.split("==")
        stem = re.sub(r"[-_.]+", "_", name).lower()
        matches = [p for p in dest.glob("*.whl") if p.name.lower().startswith(f"{stem}-{version}-")]
        if len(matches) != 1:
            raise SystemExit(
                f"{dest}: expected one wheel of {spec}, found {[p.name for p in matches]}"
            )
        found.append(matches[0])
    return found


def wheel_cuda(wheel: Path) -> str | None:
    """CUDA major version a wheel says it is built for (trove classifier), None if it names none."""
    with zipfile.ZipFile(wheel) as z:
        meta = next(
            n for n in z.namelist() if n.endswith(".dist-info/METADATA") and n.count("/") == 1
        )
        m = re.findall(r"NVIDIA CUDA :: (\d+)", z.read(meta).decode())
    return max(m, key=int) if m else None


def description_archive(dest: Path) -> Path:
    """`g1_description.tar.xz`: the configured URDF and the meshes it names, nothing else.

    Deterministic (sorted names, zero times and owners), so the same description gives the same
    sha256 and bundle id.
    """
    if os.environ.get(DESCRIPTION_ENV):
        raise SystemExit(
            f"unset {DESCRIPTION_ENV}: the bundle is made from the installed example-robot-data"
        )
    urdf = load_robot_config().urdf_path
    meshes = sorted(set(re.findall(r'filename="[^"]*/meshes/([^"]+)"', urdf.read_text())))
    top = urdf.parent.parent
    names = [f"urdf/{urdf.name}"] + [f"meshes/{m}" for m in meshes]
    path = dest / "g1_description.tar.xz"
    with tarfile.open(path, "w:xz") as tar:
        for name in names:
            data = (top / name).read_bytes()
            info = tarfile.TarInfo(f"g1_description/{name}")
            info.size, info.mode = len(data), 0o644
            tar.addfile(info, io.BytesIO(data))
    return path


def sample_library(cfg: BundleCfg, dest: Path) -> Path:
    path = dest / "sample.h5"
    if cfg.library is not None:
        shutil.copyfile(cfg.library, path)
        return path
    cmd = [sys.executable, "-m", "stubborn.cli.main", "retarget", "-o", str(path), "--overwrite"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return path


def split(path: Path, piece_bytes: int, dest: Path) -> list[dict]:
    """Pieces `<file>.<k>of<n>` of at most piece_bytes, with their sizes and sha256."""
    size = path.stat().st_size
    n = max(1, -(-size // piece_bytes))
    pieces = []
    with path.open("rb") as f:
        for k in range(1, n + 1):
            data = f.read(piece_bytes)
            name = f"{path.name}.{k}of{n}"
            (dest / name).write_bytes(data)
            pieces.append(
                {"name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            )
    return pieces


def assign_runs(pieces: list[dict], run_bytes: int) -> int:
    """First fit by decreasing size: sets each piece's `run` (1-based); returns the number of runs."""
    loads: list[int] = []
    for piece in sorted(pieces, key=lambda p: -p["size"]):
        run = next((i for i, used in enumerate(loads) if used + piece["size"] <= run_bytes), None)
        if run is None:
            loads.append(0)
            run = len(loads) - 1
        loads[run] += piece["size"]
        piece["run"] = run + 1
    return len(loads)


def pack(files: list[tuple[str, Path]], bundle: Path, run_bytes: int, header: dict) -> dict:
    """Split `files` ((kind, path): wheel, description or file) into run folders under `bundle`.

    Every run folder gets the whole manifest: the first run folder to arrive tells the store
    about every piece, so it can say which are still missing.
    """
    shutil.rmtree(bundle, ignore_errors=True)
    pieces_dir = bundle / "pieces"
    pieces_dir.mkdir(parents=True)
    items = []
    for kind, path in files:
        item = {
            "kind": kind,
            "file": path.name,
            "size": path.stat().st_size,
            "sha256": sha256_file(path),
        }
        if kind == "wheel":
            item["name"], item["version"] = path.name.split("-")[:2]
        item["pieces"] = split(path, run_bytes, pieces_dir)
        items.append(item)
    runs = assign_runs([p for item in items for p in item["pieces"]], run_bytes)
    manifest = {"format": 1, **header, "run_bytes": run_bytes, "runs": runs, "items": items}
    manifest["bundle_id"] = hashlib.sha256(
        json.dumps(manifest, sort_keys=True).encode()
    ).hexdigest()
    text = json.dumps(manifest, indent=1).encode()
    (bundle / "manifest.json").write_bytes(text)
    for k in range(1, runs + 1):
        (bundle / f"run{k}").mkdir()
        (bundle / f"run{k}" / "manifest.json").write_bytes(text)
    for item in items:
        for p in item["pieces"]:
            os.replace(pieces_dir / p["name"], bundle / f"run{p['run']}" / p["name"])
    pieces_dir.rmdir()
    return manifest


def build(cfg: BundleCfg) -> dict:
    tree = working_tree_bytes()
    run_bytes = int(
        (cfg.run_mib or RUN_LIMIT_MIB - cfg.margin_mib) * MIB - (0 if cfg.run_mib else tree)
    )
    wheels = download_wheels(cfg, cfg.out / "wheels" / cfg.tag)
    header = {
        "python": cfg.python,
        "python_tag": cfg.tag,
        "machine": "Linux-x86_64",
        "cuda": max(filter(None, map(wheel_cuda, wheels)), key=int, default=None),
        "not_needed": cfg.not_needed,
    }
    bundle = cfg.out / cfg.tag
    with tempfile.TemporaryDirectory() as tmp:
        files = [("wheel", w) for w in wheels]
        files += [
            ("description", description_archive(Path(tmp))),
            ("file", sample_library(cfg, Path(tmp))),
        ]
        manifest = pack(files, bundle, run_bytes, header)
    report(manifest, bundle, tree)
    return manifest


def report(manifest: dict, bundle: Path, tree: int) -> None:
    print(
        f"bundle {manifest['bundle_id'][:12]} for Python {manifest['python']}, CUDA {manifest['cuda']}: {bundle}"
    )
    for item in manifest["items"]:
        print(f"  {item['file']:<70} {item['size'] / MIB:8.2f} MiB  {len(item['pieces'])} piece(s)")
    total = sum(item["size"] for item in manifest["items"])
    pieces = sum(len(item["pieces"]) for item in manifest["items"])
    print(f"  {'total':<70} {total / MIB:8.2f} MiB  {pieces} piece(s)")
    runs, limit = manifest["runs"], manifest["run_bytes"] / MIB
    print(f"working tree {tree / MIB:.2f} MiB; {runs} run(s) of at most {limit:.2f} MiB of pieces:")
    where = bundle.relative_to(REPO) if bundle.is_relative_to(REPO) else bundle
    for k in range(1, runs + 1):
        size = sum(f.stat().st_size for f in (bundle / f"run{k}").iterdir())
        print(f'  run {k}: carry ["{where}/run{k}"], {size / MIB:.2f} MiB')


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--python", default=BundleCfg.python, help="target Python version (3.12 on the GPU machine)"
    )
    parser.add_argument("--out", type=Path, default=BundleCfg.out)
    parser.add_argument(
        "--run-mib", type=float, default=None, help="MiB of pieces per run (default: fits 64 MiB)"
    )
    parser.add_argument(
        "--library", type=Path, default=None, help="motion library to send instead of the sample"
    )
    parser.add_argument(
        "--warp-lang", default=None, help="another warp-lang version (e.g. for another CUDA)"
    )
    args = parser.parse_args(argv)
    wheels = WHEELS
    if args.warp_lang:
        wheels = tuple(
            f"warp-lang=={args.warp_lang}" if w.startswith("warp-lang==") else w for w in WHEELS
        )
    build(
        BundleCfg(
            python=args.python,
            out=args.out.resolve(),
            run_mib=args.run_mib,
            wheels=wheels,
            library=args.library,
        )
    )


if __name__ == "__main__":
    main()
