"""A convolution's gradient inside a loop on XLA:CPU, against outside one (why conv-stem hosts take 1 slice).

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python -m benchmarks.perf.conv_in_loop     # ~30 s; one pinned core

The first stem conv of pi05_mini_conv_base (3x3, stride 2, 3 -> 32 channels, 72x96 images, batch 96 = 32
observations x 3 views): the gradient wrt its kernel of sum(sin(conv)), over the whole batch at once and as
benchmarks.run.train's 4 gradient slices do it (a lax.scan over 4 slices, gradients summed). The same for the
convolution written as 9 strided slices and one matmul (im2col). Each row is the median of --reps calls.
Writes benchmarks/results/conv_in_loop_<platform>.json (command, device, versions, date, rows).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks.perf import write_record
from benchmarks.perf.peaks import median_ms


@dataclasses.dataclass(frozen=True)
class Args:
    batch: int = 96
    slices: int = 4
    reps: int = 5
    out: str | None = None  # default: benchmarks/results/conv_in_loop_<platform>.json


def conv(x, k):
    return jax.lax.conv_general_dilated(x, k, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def im2col(x, k):
    """The same stride-2 SAME conv on even sizes (XLA pads (0, 1)): 9 strided slices, one matmul."""
    xp = jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0)))
    h, w = x.shape[1] // 2, x.shape[2] // 2
    cols = [xp[:, dy:dy + 2 * h:2, dx:dx + 2 * w:2] for dy in range(3) for dx in range(3)]
    return jnp.concatenate(cols, -1) @ k.reshape(-1, k.shape[-1])


def main(argv: list[str] | None = None) -> dict:
    a = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((a.batch, 72, 96, 3)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 3, 32)) * 0.1, jnp.float32)
    rows = []
    for name, f in (("lax_conv", conv), ("im2col", im2col)):
        grad = jax.grad(lambda k, x, f=f: jnp.sum(jnp.sin(f(x, k))))
        whole = jax.jit(grad)

        @jax.jit
        def sliced(k, x, grad=grad):
            xs = x.reshape(a.slices, -1, *x.shape[1:])
            return jax.lax.scan(lambda c, xi: (c + grad(k, xi), None), jnp.zeros_like(k), xs)[0]

        diff = float(jnp.max(jnp.abs(whole(k, x) - sliced(k, x))) / jnp.max(jnp.abs(whole(k, x))))
        w_ms = median_ms(lambda f=whole: f(k, x), a.reps)
        s_ms = median_ms(lambda f=sliced: f(k, x), a.reps)
        rows.append({"conv": name, "whole_ms": w_ms, "in_scan_ms": s_ms, "in_scan_over_whole": s_ms / w_ms,
                     "rel_diff": diff})
        print(f"{name:9s} whole {w_ms:8.1f} ms   {a.slices} slices in a scan {s_ms:8.1f} ms "
              f"({s_ms / w_ms:.2f}x)")
    return write_record("conv_in_loop", argv, a.out, batch=a.batch, slices=a.slices, reps=a.reps, rows=rows)


if __name__ == "__main__":
    main()
