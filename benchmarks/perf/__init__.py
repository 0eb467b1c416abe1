"""Performance benchmarks (GPU and CPU): `python -m benchmarks.perf.NAME`."""

from __future__ import annotations

import datetime
import platform
import sys

import flax
import jax

from benchmarks.data.fileio import write_json


def write_record(name: str, argv: list[str] | None, out: str | None, **fields) -> dict:
    """Write benchmarks/results/<name>_<platform>.json (or out): the command, device, versions and date of
    `python -m benchmarks.perf.<name>`, then fields; print and return the record."""
    dev = jax.devices()[0]
    rec = {
        "command": " ".join([f"python -m benchmarks.perf.{name}", *(argv or sys.argv[1:])]),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "versions": {"jax": jax.__version__, "flax": flax.__version__, "python": platform.python_version()},
        **fields,
    }
    path = out or f"benchmarks/results/{name}_{dev.platform}.json"
    write_json(path, rec, indent=2)
    print(f"wrote {path}")
    return rec
