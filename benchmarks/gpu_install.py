"""Install a bundle made by gpu_bundle.py on a machine that reaches no package registry.

Runs with the standard library and the machine's own pip only (nothing of Stubborn is importable
before it has run). A bundle arrives as pieces over several runs of the device tool, one run
folder (``gpu_bundle/cp312/runK``, each with a copy of ``manifest.json``) per run; the pieces are
kept in a persistent store (default /tmp/stubborn_gpu) until every one is there:

    python3 benchmarks/gpu_install.py receive gpu_bundle/cp312/run1     # run 1: keep the pieces
    python3 benchmarks/gpu_install.py install gpu_bundle/cp312/run3     # last run: receive, install
    . /tmp/stubborn_gpu/env.sh                                          # PYTHONPATH, G1 description

``install`` checks everything before it changes anything: every piece present and matching its
sha256, this Python (version, platform) and CUDA driver the bundle was made for, and every
requirement of every wheel satisfied by the bundle or by the machine. Then it joins the pieces,
checks each whole file's sha256, installs the wheels with ``pip install --no-index --no-deps
--target`` into a staging folder and moves it into place; a failure leaves the previous install
as it was. Problems are named (piece, file, requirement) and exit with code 2. ``status`` says
what is there and what is missing.

The store afterwards: ``site/`` (the wheels, on PYTHONPATH), ``src/stubborn`` (a link to this
checkout's root package, as pyproject.toml's package-dir says, so no build backend is needed),
``g1_description/`` (for STUBBORN_G1_DESCRIPTION), the bundle's files (the sample library) and
``env.sh``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tarfile
import tomllib
import zipfile
from dataclasses import dataclass
from email.parser import Parser
from importlib import metadata
from pathlib import Path

EXIT_BAD_INPUT = 2
CHUNK = 1 << 20  # bytes per read while hashing or joining


class BundleError(Exception):
    """What is wrong with the bundle or this machine, said so that the user can act on it."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def read_manifest(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleError(
            f"{path}: no readable bundle manifest ({exc}); rebuild the bundle"
        ) from None
    if doc.get("format") != 1 or "bundle_id" not in doc:
        raise BundleError(f"{path}: not a gpu_bundle.py manifest (format {doc.get('format')!r})")
    return doc


@dataclass
class Store:
    """The persistent folder on the machine: pieces as they arrive, then the install."""

    root: Path

    @property
    def pieces(self) -> Path:
        return self.root / "pieces"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    def manifest(self) -> dict | None:
        return read_manifest(self.manifest_path) if self.manifest_path.exists() else None

    def adopt(self, manifest: dict) -> None:
        """Take this bundle's manifest; pieces of another bundle are dropped (they cannot join)."""
        current = self.manifest()
        if current is not None and current["bundle_id"] == manifest["bundle_id"]:
            return
        if current is not None:
            print(
                f"store {self.root}: bundle {current['bundle_id'][:12]} replaced by {manifest['bundle_id'][:12]}"
            )
            shutil.rmtree(self.pieces, ignore_errors=True)
        self.pieces.mkdir(parents=True, exist_ok=True)
        write_atomic(self.manifest_path, json.dumps(manifest, indent=1).encode())

    def missing(self, manifest: dict) -> list[dict]:
        return [
            p
            for item in manifest["items"]
            for p in item["pieces"]
            if not (self.pieces / p["name"]).exists()
        ]


def write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def receive(store: Store, run_dir: Path) -> list[str]:
    """Check the pieces in `run_dir` against the manifest and copy them into the store.

    Every piece is checked before any is kept: a piece with the wrong size or sha256 is an error
    naming it. Returns the names of the pieces received.
    """
    manifest = read_manifest(run_dir / "manifest.json")
    expected = {p["name"]: p for item in manifest["items"] for p in item["pieces"]}
    found = sorted(p for p in run_dir.iterdir() if p.name != "manifest.json")
    bad = []
    for path in found:
        piece = expected.get(path.name)
        if piece is None:
            bad.append(f"{path}: not a piece of bundle {manifest['bundle_id'][:12]}")
        elif path.stat().st_size != piece["size"]:
            bad.append(f"{path}: {path.stat().st_size} bytes, the manifest says {piece['size']}")
        elif sha256_file(path) != piece["sha256"]:
            bad.append(f"{path}: sha256 differs from the manifest's (damaged in transfer?)")
    if bad:
        raise BundleError("; ".join(bad) + f"; copy {run_dir} again (or rebuild the bundle)")
    store.adopt(manifest)
    for path in found:
        dest = store.pieces / path.name
        tmp = dest.with_name(f".{dest.name}.tmp")
        shutil.copyfile(path, tmp)
        os.replace(tmp, dest)
    return [p.name for p in found]


def describe_missing(manifest: dict, missing: list[dict]) -> str:
    runs = sorted({p["run"] for p in missing})
    names = ", ".join(p["name"] for p in missing)
    return f"{len(missing)} piece(s) missing, from run folder(s) {', '.join(f'run{r}' for r in runs)}: {names}"


# -- checks before installing ------------------------------------------------------------------


def _packaging():
    """`packaging` (requirements, markers, versions): the machine's own, else the copy inside pip."""
    try:
        from packaging.requirements import Requirement
        from packaging.utils import canonicalize_name
    except ImportError:
        from pip._vendor.packaging.requirements import Requirement
        from pip._vendor.packaging.utils import canonicalize_name
    return Requirement, canonicalize_name


def check_interpreter(manifest: dict, require_cuda: bool) -> list[str]:
    """This Python, platform and (on a GPU run) CUDA driver against what the bundle was built for."""
    problems = []
    here = f"{sys.version_info.major}.{sys.version_info.minor}"
    if here != manifest["python"]:
        problems.append(
            f"the bundle holds wheels for Python {manifest['python']} ({manifest['python_tag']}), this is "
            f"Python {here} ({sys.executable}); rebuild it with gpu_bundle.py --python {here}"
        )
    machine = f"{platform.system()}-{platform.machine()}"
    if machine != manifest["machine"]:
        problems.append(f"the bundle is for {manifest['machine']}, this machine is {machine}")
    cuda = manifest.get("cuda")
    if cuda and require_cuda:
        driver = driver_cuda_version()
        if driver is None:
            problems.append(
                f"the bundle's warp-lang needs CUDA {cuda}, but nvidia-smi reports no driver here"
            )
        elif int(driver.split(".")[0]) < int(cuda):
            problems.append(
                f"the bundle's warp-lang is built for CUDA {cuda}, this driver supports CUDA {driver} at most; "
                "rebuild the bundle with a warp-lang for this CUDA (gpu_bundle.py --warp-lang)"
            )
    return problems


def driver_cuda_version() -> str | None:
    """The highest CUDA version the driver supports, from nvidia-smi's header (None: no driver)."""
    try:
        out = subprocess.run(["nvidia-smi"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    m = re.search(r"CUDA Version:\s*([0-9.]+)", out)
    return m.group(1) if m else None


def installed_version(name: str, store: Path) -> str | None:
    """Version of a distribution of this Python outside the store (None: not installed).

    The store is left out so that a second install (env.sh already sourced) sees the machine.
    """
    store = str(store.resolve())
    path = [p for p in sys.path if not str(Path(p or ".").resolve()).startswith(store)]
    dist = next(iter(metadata.distributions(name=name, path=path)), None)
    return None if dist is None else dist.version


def wheel_requirements(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as z:
        name = next(
            n for n in z.namelist() if n.endswith(".dist-info/METADATA") and n.count("/") == 1
        )
        meta = Parser().parsestr(z.read(name).decode())
    return meta.get_all("Requires-Dist") or []


def check_requirements(manifest: dict, wheels: dict[str, Path], store: Path) -> list[str]:
    """Every requirement of every wheel, in this Python: met by the bundle or by the machine.

    Requirements the manifest lists as not needed (with why) are skipped: Stubborn's training and
    evaluation never import them.
    """
    Requirement, canon = _packaging()
    bundled = {
        canon(item["name"]): item["version"]
        for item in manifest["items"]
        if item["kind"] == "wheel"
    }
    not_needed = {canon(k) for k in manifest.get("not_needed", {})}
    problems = []
    for item in manifest["items"]:
        if item["kind"] != "wheel":
            continue
        for text in wheel_requirements(wheels[item["file"]]):
            req = Requirement(text)
            if req.marker is not None and not req.marker.evaluate({"extra": ""}):
                continue
            name = canon(req.name)
            if name in not_needed:
                continue
            version = bundled.get(name) or installed_version(req.name, store)
            if version is None:
                problems.append(
                    f"{item['name']} requires {text}: neither in the bundle nor installed here"
                )
            elif req.specifier and not req.specifier.contains(version, prereleases=True):
                where = "the bundle's" if name in bundled else "the installed"
                problems.append(f"{item['name']} requires {text}: {where} {req.name} is {version}")
    return problems


# -- installing --------------------------------------------------------------------------------


def join_pieces(store: Store, item: dict, dest: Path) -> None:
    """Concatenate an item's pieces into `dest`, checking the whole file's sha256."""
    h = hashlib.sha256()
    tmp = dest.with_name(f".{dest.name}.tmp")
    with tmp.open("wb") as out:
        for piece in item["pieces"]:
            with (store.pieces / piece["name"]).open("rb") as f:
                while block := f.read(CHUNK):
                    h.update(block)
                    out.write(block)
    if h.hexdigest() != item["sha256"]:
        tmp.unlink()
        raise BundleError(
            f"{item['file']}: joined from its pieces, its sha256 differs from the manifest's"
        )
    os.replace(tmp, dest)


def link_source(repo: Path, dest: Path) -> None:
    """`dest/stubborn`: a link to the root package's folder (pyproject.toml's package-dir), which
    holds every subpackage in the folder of its name, so no build backend is needed."""
    dirs = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    for package, folder in dirs.items():
        parent, _, leaf = package.rpartition(".")
        if parent and Path(dirs.get(parent, parent)) / leaf != Path(folder):
            raise BundleError(
                f"{repo}/pyproject.toml maps {package} to {folder}, outside {parent}'s folder"
            )
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    (tmp / "stubborn").symlink_to((repo / dirs["stubborn"]).resolve())
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)


def install(store: Store, require_cuda: bool, repo: Path) -> None:
    manifest = store.manifest()
    if manifest is None:
        raise BundleError(
            f"store {store.root} holds no bundle yet: run `receive` with a run folder first"
        )
    missing = store.missing(manifest)
    if missing:
        raise BundleError(
            describe_missing(manifest, missing) + "; send them with `receive`, then `install` again"
        )
    problems = check_interpreter(manifest, require_cuda)
    if problems:
        raise BundleError("; ".join(problems))
    done = store.root / "installed.json"
    if done.exists() and json.loads(done.read_text()).get("bundle_id") == manifest["bundle_id"]:
        print(f"bundle {manifest['bundle_id'][:12]} already installed in {store.root}")
    else:
        install_files(store, manifest)
        write_atomic(done, json.dumps({"bundle_id": manifest["bundle_id"]}).encode())
    link_source(repo, store.root / "src")
    write_env(store, manifest)


def install_files(store: Store, manifest: dict) -> None:
    work = store.root / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    files = {}
    for item in manifest["items"]:
        files[item["file"]] = work / item["file"]
        join_pieces(store, item, files[item["file"]])
    problems = check_requirements(manifest, files, store.root)
    if problems:
        raise BundleError("; ".join(problems))
    wheels = []
    for item in manifest["items"]:
        if item["kind"] != "wheel":
            continue
        have = installed_version(item["name"], store.root)
        if have == item["version"]:
            print(f"{item['name']} {have} is installed here already: not installed again")
        else:
            wheels.append(str(files[item["file"]]))
    site = store.root / "site"
    staging = store.root / ".site.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--quiet",
        "--no-index",
        "--no-deps",
        "--no-compile",
    ]
    cmd += ["--no-cache-dir", "--disable-pip-version-check", "--target", str(staging), *wheels]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if wheels and subprocess.run(cmd, env=env).returncode != 0:
        shutil.rmtree(staging, ignore_errors=True)
        raise BundleError(
            f"pip could not install {', '.join(Path(w).name for w in wheels)}; nothing was changed"
        )
    staging.mkdir(exist_ok=True)
    for item in manifest["items"]:
        if item["kind"] == "description":
            unpack(files[item["file"]], store.root / "g1_description")
        elif item["kind"] == "file":
            os.replace(files[item["file"]], store.root / item["file"])
    shutil.rmtree(site, ignore_errors=True)
    os.replace(staging, site)
    shutil.rmtree(work)
    print(f"installed {len(wheels)} wheel(s) into {site}")


def unpack(archive: Path, dest: Path) -> None:
    """Unpack the description archive (one top folder `g1_description/`) as `dest`."""
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    with tarfile.open(archive) as tar:
        tar.extractall(tmp, filter="data")
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp / "g1_description", dest)
    tmp.rmdir()


def write_env(store: Store, manifest: dict) -> None:
    root = store.root.resolve()
    lines = [
        f"# written by benchmarks/gpu_install.py for bundle {manifest['bundle_id'][:12]}",
        f'export PYTHONPATH="{root}/site:{root}/src${{PYTHONPATH:+:$PYTHONPATH}}"',
        f'export STUBBORN_G1_DESCRIPTION="{root}/g1_description"',
        f'export STUBBORN_BUNDLE="{root}"',
    ]
    write_atomic(store.root / "env.sh", ("\n".join(lines) + "\n").encode())
    print(f"ready: . {root}/env.sh")


def status(store: Store) -> None:
    manifest = store.manifest()
    if manifest is None:
        print(f"store {store.root}: empty")
        return
    total = sum(len(item["pieces"]) for item in manifest["items"])
    missing = store.missing(manifest)
    print(
        f"store {store.root}: bundle {manifest['bundle_id'][:12]}, {total - len(missing)}/{total} pieces"
    )
    if missing:
        print(describe_missing(manifest, missing))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("command", choices=["receive", "install", "status"])
    parser.add_argument(
        "run_dirs", nargs="*", type=Path, help="run folders of the bundle to receive first"
    )
    parser.add_argument(
        "--store",
        type=Path,
        default=Path(os.environ.get("STUBBORN_GPU_STORE", "/tmp/stubborn_gpu")),
    )
    parser.add_argument(
        "--require-cuda", action="store_true", help="fail unless the CUDA driver suits warp-lang"
    )
    parser.add_argument("--repo", type=Path, default=Path(__file__).resolve().parent.parent)
    args = parser.parse_args(argv)
    store = Store(args.store)
    store.root.mkdir(parents=True, exist_ok=True)
    try:
        for run_dir in args.run_dirs:
            if not (run_dir / "manifest.json").is_file():
                raise BundleError(
                    f"{run_dir}: no manifest.json: not a run folder of gpu_bundle.py (carried?)"
                )
            names = receive(store, run_dir)
            print(f"received {len(names)} piece(s) from {run_dir}")
        if args.command == "install":
            install(store, args.require_cuda, args.repo)
        else:
            status(store)
    except BundleError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
