"""Drop from the carried wheels what the GPU scripts never import, so that the working tree and `.whl` fit
the device's 64 MiB carry:

    python3 benchmarks/gpu/slim_wheels.py .whl     # in place; a second run finds nothing left to drop

mujoco's wheel carries the experimental Studio viewer (about 16 of its 27 MB: `mujoco/experimental/`),
and mujoco-mjx's its own test models (`mujoco/mjx/test_data/`, 6.5 of 7.2 MB). Neither is imported by
`import mujoco` or `from mujoco import mjx` (their optional viewers are try-imported); nor are the Filament
renderer's and the simulate viewer's bindings (`mujoco/_render_filament.*.so`, `mujoco/_simulate.*.so`,
about 2.4 MB of the slimmed wheel), which only `mujoco.viewer` and `mujoco.mjrf` load. Each slimmed
wheel keeps its name, its other members byte for byte, and a RECORD without the dropped files.
"""

from __future__ import annotations

import fnmatch
import glob
import os
import sys
import zipfile

CARRY_LIMIT = 64 * 2**20  # bytes: the device's working tree, tracked files and carried .whl together
CARRY_BLOCK = 4096  # the device counts each file in whole 4 KiB blocks: on 2026-12-25 it refused a tree of
# 63.7 MiB of bytes, 65.5 MiB in blocks (855 tracked files and the wheels)
# the cp312 wheels of DEVELOPERS.md's list after slim() (mujoco 3.17.0 7.7 MB of 11.2), in blocks, measured
# 2026-12-25: what the tracked tree must leave room for (tests/test_slim_wheels.py holds the tree to it)
SLIM_WHEELS_BYTES = 10_338_304


def carried_bytes(size: int) -> int:
    """What one file of size bytes counts against CARRY_LIMIT: its whole blocks."""
    return -(-size // CARRY_BLOCK) * CARRY_BLOCK


# wheel glob -> fnmatch patterns of the members dropped from it ('*' spans folders too)
DROPPED = {
    # + the Filament renderer and the native simulate viewer's bindings (4.9 + 1.0 MB unpacked): only
    # mujoco.viewer and mujoco.mjrf import them; this project renders with its own JAX ray caster.
    # + the bundled plugins (sensor, sdf, elasticity, actuator: 0.5 MB packed), which `import mujoco` loads
    # by walking mujoco/plugin/ (a missing folder walks to nothing) and no model here names; the C headers,
    # the test models and the *_test.py modules (0.4 MB packed), which nothing imports
    "mujoco-3.*.whl": ("mujoco/experimental/*", "mujoco/_render_filament.*", "mujoco/_simulate.*",
                       "mujoco/plugin/*", "mujoco/include/*", "mujoco/testdata/*", "mujoco/*_test.py"),
    "mujoco_mjx-3.*.whl": ("mujoco/mjx/test_data/*",),
}

# Whole wheels nothing on the device imports: glfw and PyOpenGL serve only mujoco.Renderer's OpenGL path
# (test_render's comparison, which skips without a GL context; the bare GPU image has none unless the
# device README's .gl packages are carried). PyOpenGL 4.0 alone is 3.1 MB, past the carry's room
# (2026-12-25: a fresh download was 13.4 MB of wheels with them, 10.1 without).
UNUSED_WHEELS = ("glfw-*.whl", "pyopengl-*.whl", "PyOpenGL-*.whl")


def dropped(name: str, patterns: tuple[str, ...]) -> bool:
    """Whether the wheel member `name` matches one of the fnmatch patterns."""
    return any(fnmatch.fnmatchcase(name, p) for p in patterns)


def slim(path: str, patterns: tuple[str, ...]) -> tuple[int, int]:
    """Rewrite the wheel at path without the members that match patterns; (members dropped, bytes saved)."""
    with zipfile.ZipFile(path) as src:
        infos = src.infolist()
        drop = [i for i in infos if dropped(i.filename, patterns)]
        if not drop:
            return 0, 0
        tmp = path + ".slim"
        with zipfile.ZipFile(tmp, "w") as dst:
            for info in infos:
                if dropped(info.filename, patterns):
                    continue
                data = src.read(info)
                if info.filename.endswith(".dist-info/RECORD"):  # RECORD lists every file: drop theirs too
                    data = b"".join(line for line in data.splitlines(keepends=True)
                                    if not dropped(line.decode().split(",", 1)[0], patterns))
                dst.writestr(info, data, compress_type=info.compress_type)
    before = os.path.getsize(path)
    os.replace(tmp, path)
    return len(drop), before - os.path.getsize(path)


def main(argv: list[str]) -> None:
    if len(argv) != 1 or not os.path.isdir(argv[0]):
        raise SystemExit("usage: python3 benchmarks/gpu/slim_wheels.py WHEEL_DIR")
    for wheel_glob in UNUSED_WHEELS:
        for path in sorted(glob.glob(os.path.join(argv[0], wheel_glob))):
            os.remove(path)
            print(f"{os.path.basename(path)}: removed (unused on the device)")
    for wheel_glob, patterns in DROPPED.items():
        for path in sorted(glob.glob(os.path.join(argv[0], wheel_glob))):
            n, saved = slim(path, patterns)
            print(f"{os.path.basename(path)}: dropped {n} members, {saved / 1e6:.1f} MB")


if __name__ == "__main__":
    main(sys.argv[1:])
