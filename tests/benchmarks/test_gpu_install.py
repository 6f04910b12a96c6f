"""The offline bundle (benchmarks/gpu_bundle.py) and its install step (benchmarks/gpu_install.py).

Small fake wheels stand in for the real ones; pip installs them with --no-index, so nothing here
reaches a registry. Each failure must be named and leave nothing installed.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import gpu_bundle  # noqa: E402
import gpu_install  # noqa: E402

PYTHON = f"{sys.version_info.major}.{sys.version_info.minor}"


def fake_wheel(folder: Path, name: str, version: str, requires=(), payload: int = 3000) -> Path:
    """A pure-Python wheel `name` with `payload` bytes of data (so that it splits into pieces)."""
    path = folder / f"{name}-{version}-py3-none-any.whl"
    info = f"{name}-{version}.dist-info"
    meta = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
    meta += "".join(f"Requires-Dist: {r}\n" for r in requires)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{name}/__init__.py", f"VERSION = {version!r}\n")
        z.writestr(f"{name}/data.bin", bytes(range(256)) * (payload // 256 + 1))
        z.writestr(f"{info}/METADATA", meta)
        z.writestr(
            f"{info}/WHEEL",
            "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
        )
        z.writestr(f"{info}/RECORD", "")
    return path


def description(folder: Path) -> Path:
    import tarfile

    src = folder / "src" / "g1_description"
    (src / "urdf").mkdir(parents=True)
    (src / "urdf" / "g1.urdf").write_text("<robot/>")
    path = folder / "g1_description.tar.xz"
    with tarfile.open(path, "w:xz") as tar:
        tar.add(src, arcname="g1_description")
    return path


@pytest.fixture
def bundle(tmp_path):
    """A bundle of two fake wheels (one needing the other), a description and a file, in pieces of
    at most 1500 bytes, runs of at most 4000."""
    src = tmp_path / "in"
    src.mkdir()
    (src / "sample.h5").write_bytes(b"library" * 100)
    needs = ["fakeb==2.0", "glfw", "fakec; python_version < '3'"]  # bundled, not needed, not here
    files = [
        ("wheel", fake_wheel(src, "fakea", "1.0", requires=needs, payload=9000)),
        ("wheel", fake_wheel(src, "fakeb", "2.0")),
        ("description", description(src)),
        ("file", src / "sample.h5"),
    ]
    header = {
        "python": PYTHON,
        "python_tag": "cp" + PYTHON.replace(".", ""),
        "machine": "Linux-x86_64",
        "cuda": "13",
        "not_needed": {"glfw": "windows"},
    }
    manifest = gpu_bundle.pack(files, tmp_path / "bundle", 4000, header)
    return tmp_path / "bundle", manifest


def run(*args) -> int:
    return gpu_install.main([str(a) for a in args])


def test_pack_splits_and_fills_runs(bundle):
    root, manifest = bundle
    assert manifest["runs"] >= 2
    for k in range(1, manifest["runs"] + 1):
        files = list((root / f"run{k}").iterdir())
        assert sum(f.stat().st_size for f in files if f.name != "manifest.json") <= 4000
        assert json.loads((root / f"run{k}" / "manifest.json").read_text()) == manifest
    wheel = next(i for i in manifest["items"] if i["name"] == "fakea")
    assert len(wheel["pieces"]) > 1 and all(p["size"] <= 4000 for p in wheel["pieces"])
    assert sum(p["size"] for p in wheel["pieces"]) == wheel["size"]


def test_pieces_over_several_runs_then_install(bundle, tmp_path, capsys):
    root, manifest = bundle
    store = tmp_path / "store"
    runs = [root / f"run{k}" for k in range(1, manifest["runs"] + 1)]
    assert run("receive", runs[0], "--store", store) == 0
    # an install before the last pieces arrived names them and installs nothing
    assert run("install", "--store", store) == 2
    err = capsys.readouterr().err
    assert "missing" in err and f"run{manifest['runs']}" in err
    assert not (store / "site").exists()
    assert run("install", *runs[1:], "--store", store) == 0
    site = store / "site"
    assert (site / "fakea" / "__init__.py").read_text() == "VERSION = '1.0'\n"
    assert (site / "fakeb").is_dir()
    assert (store / "g1_description" / "urdf" / "g1.urdf").read_text() == "<robot/>"
    assert (store / "sample.h5").read_bytes() == b"library" * 100
    env = (store / "env.sh").read_text()
    assert f"{store.resolve()}/site" in env and "STUBBORN_G1_DESCRIPTION" in env
    # the source links give `stubborn` as pyproject.toml lays it out
    assert (store / "src" / "stubborn" / "trainer").resolve() == (REPO / "trainer").resolve()
    dirs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    linked = (store / "src" / "stubborn" / "__init__.py").resolve()
    assert linked == (REPO / dirs["stubborn"] / "__init__.py").resolve()
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import fakea, stubborn.data, stubborn.motionlib.robot.config as c; print(fakea.VERSION)",
        ],
        env={"PYTHONPATH": f"{site}:{store / 'src'}", "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "1.0"
    # a second install of the same bundle changes nothing
    assert run("install", "--store", store) == 0
    assert "already installed" in capsys.readouterr().out


def test_damaged_piece_is_named_and_not_kept(bundle, tmp_path, capsys):
    root, _ = bundle
    piece = next(p for p in sorted((root / "run1").iterdir()) if p.name != "manifest.json")
    data = bytearray(piece.read_bytes())
    data[0] ^= 0xFF
    piece.write_bytes(bytes(data))
    store = tmp_path / "store"
    assert run("receive", root / "run1", "--store", store) == 2
    err = capsys.readouterr().err
    assert piece.name in err and "sha256" in err
    assert not (store / "pieces").exists() or not any((store / "pieces").iterdir())


def test_missing_run_folder_and_foreign_file(bundle, tmp_path, capsys):
    root, _ = bundle
    assert run("install", tmp_path / "nowhere", "--store", tmp_path / "store") == 2
    assert "no manifest.json" in capsys.readouterr().err
    (root / "run1" / "stray.bin").write_bytes(b"x")
    assert run("receive", root / "run1", "--store", tmp_path / "store") == 2
    assert "stray.bin: not a piece" in capsys.readouterr().err


def all_runs(root: Path, manifest: dict) -> list[Path]:
    return [root / f"run{k}" for k in range(1, manifest["runs"] + 1)]


def retarget_manifest(root: Path, manifest: dict, **changes) -> None:
    """Change the manifest in every run folder (a bundle built for another machine)."""
    manifest = {**manifest, **changes}
    for run_dir in all_runs(root, manifest):
        (run_dir / "manifest.json").write_text(json.dumps(manifest))


def test_python_mismatch_is_refused_before_anything(bundle, tmp_path, capsys):
    root, manifest = bundle
    retarget_manifest(root, manifest, python="3.99", python_tag="cp399")
    store = tmp_path / "store"
    assert run("install", *all_runs(root, manifest), "--store", store) == 2
    err = capsys.readouterr().err
    assert "Python 3.99" in err and f"--python {PYTHON}" in err
    assert not (store / "site").exists() and not (store / "work").exists()


def test_cuda_mismatch_is_refused(bundle, tmp_path, capsys, monkeypatch):
    root, manifest = bundle
    monkeypatch.setattr(gpu_install, "driver_cuda_version", lambda: "12.4")
    assert (
        run("install", *all_runs(root, manifest), "--store", tmp_path / "store", "--require-cuda")
        == 2
    )
    err = capsys.readouterr().err
    assert "built for CUDA 13" in err and "12.4" in err
    monkeypatch.setattr(gpu_install, "driver_cuda_version", lambda: None)
    assert run("install", "--store", tmp_path / "store", "--require-cuda") == 2
    assert "no driver" in capsys.readouterr().err
    assert not (tmp_path / "store" / "site").exists()


def test_unmet_requirement_is_named_and_nothing_installed(tmp_path, capsys):
    src = tmp_path / "in"
    src.mkdir()
    wheel = fake_wheel(src, "fakea", "1.0", requires=["surely-not-installed>=1", "pip>=9999"])
    header = {
        "python": PYTHON,
        "python_tag": "cp",
        "machine": "Linux-x86_64",
        "cuda": None,
        "not_needed": {},
    }
    manifest = gpu_bundle.pack([("wheel", wheel)], tmp_path / "bundle", 10_000, header)
    store = tmp_path / "store"
    assert run("install", *all_runs(tmp_path / "bundle", manifest), "--store", store) == 2
    err = capsys.readouterr().err
    assert "surely-not-installed>=1: neither in the bundle nor installed here" in err
    assert "pip>=9999: the installed pip is" in err
    assert not (store / "site").exists() and not (store / "installed.json").exists()


def test_whole_file_checksum_is_checked_after_joining(bundle, tmp_path, capsys):
    root, manifest = bundle
    items = [dict(i) for i in manifest["items"]]
    items[0]["sha256"] = "0" * 64
    retarget_manifest(root, manifest, items=items)
    store = tmp_path / "store"
    assert run("install", *all_runs(root, manifest), "--store", store) == 2
    assert (
        f"{items[0]['file']}: joined from its pieces, its sha256 differs" in capsys.readouterr().err
    )
    assert not (store / "site").exists()
