"""benchmarks/gpu/slim_wheels.py on a synthetic wheel: the dropped prefixes leave the archive and its RECORD,
every other member stays byte for byte, and a second run drops nothing."""

import importlib.util
import os
import shutil
import subprocess
import zipfile

import pytest

SPEC = importlib.util.spec_from_file_location(
    "slim_wheels", os.path.join(os.path.dirname(__file__), "..", "benchmarks", "gpu", "slim_wheels.py"))
slim_wheels = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(slim_wheels)


def test_slim_drops_the_prefixes_from_the_archive_and_its_record(tmp_path):
    kept = {"mujoco/__init__.py": b"import os\n", "mujoco/libmujoco.so.3": bytes(range(256)) * 40}
    dropped = {"mujoco/experimental/studio/web/app.js": b"x" * 5000, "mujoco/experimental/__init__.py": b"",
               "mujoco/plugin/libsensor.so": b"\x7fELF" * 100, "mujoco/bindings_test.py": b"import mujoco\n"}
    record = "".join(f"{name},sha256=abc,{len(data)}\n" for name, data in {**kept, **dropped}.items())
    record += "mujoco-3.17.0.dist-info/RECORD,,\n"
    path = tmp_path / "mujoco-3.17.0-cp312-cp312-manylinux_2_28_x86_64.whl"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in {**kept, **dropped}.items():
            z.writestr(name, data)
        z.writestr("mujoco-3.17.0.dist-info/RECORD", record)
    for unused in ("glfw-2.11.1-py2.py3-none-manylinux_2_28_x86_64.whl", "pyopengl-4.0.0-py3-none-any.whl"):
        (tmp_path / unused).write_bytes(b"PK")
    slim_wheels.main([str(tmp_path)])
    assert sorted(os.listdir(tmp_path)) == [path.name]  # the unused wheels are gone, the slimmed one stays
    with zipfile.ZipFile(path) as z:
        assert sorted(z.namelist()) == sorted([*kept, "mujoco-3.17.0.dist-info/RECORD"])
        assert all(z.read(name) == data for name, data in kept.items())
        lines = z.read("mujoco-3.17.0.dist-info/RECORD").decode().splitlines()
    assert [line.split(",")[0] for line in lines] == [*kept, "mujoco-3.17.0.dist-info/RECORD"]
    assert slim_wheels.slim(str(path), slim_wheels.DROPPED["mujoco-3.*.whl"]) == (0, 0)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_tracked_tree_leaves_room_for_the_wheels_in_the_device_carry():
    """Every tracked file plus the slimmed wheels fit the GPU machine's 64 MiB carry, each file counted in
    whole 4 KiB blocks as the device counts it: a commit of results or assets past it would have the next
    device call refused (the 2026-12-25 sessions' diagnostics JSONs and asset pairs did, until maps_beside
    moved the attention maps into npz files, and again until the PNGs were rewritten at zlib level 9)."""
    root = os.path.join(os.path.dirname(__file__), "..")
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True).stdout
    except subprocess.CalledProcessError:
        pytest.skip("not a git checkout")
    paths = [os.path.join(root, n) for n in names.decode().split("\0") if n]
    tracked = sum(slim_wheels.carried_bytes(os.path.getsize(p)) for p in paths if os.path.isfile(p))
    wheels = slim_wheels.SLIM_WHEELS_BYTES
    assert tracked + wheels <= slim_wheels.CARRY_LIMIT, (
        f"tracked {tracked / 2**20:.2f} MiB + wheels {wheels / 2**20:.2f} MiB > 64 MiB, in 4 KiB blocks")


def test_carried_bytes_rounds_each_file_up_to_whole_blocks():
    assert [slim_wheels.carried_bytes(n) for n in (0, 1, 4096, 4097)] == [0, 4096, 4096, 8192]
