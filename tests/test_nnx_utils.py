"""graft_jax.nnx_utils: jit_init builds the same weights as an eager build; jit_split is fn(module, ...)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from graft_jax.nnx_utils import jit_init, jit_split


class _Two(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.a = nnx.Linear(3, 4, rngs=rngs)
        self.b = nnx.Linear(4, 2, use_bias=False, rngs=rngs)

    def __call__(self, x):
        return self.b(jax.nn.relu(self.a(x)))


def test_jit_init_matches_eager_init_bitwise_and_splits_by_filter():
    make = lambda: _Two(nnx.Rngs(3))  # noqa: E731
    eager = jax.tree.leaves(nnx.state(make()))
    graphdef, state = jit_init(make)
    for x, y in zip(jax.tree.leaves(state), eager, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    graphdef, a, rest = jit_init(make, nnx.PathContains("a"), ...)
    assert sum(x.size for x in jax.tree.leaves(a)) == 3 * 4 + 4  # a's kernel and bias
    assert sum(x.size for x in jax.tree.leaves(rest)) == 4 * 2
    x = jnp.ones((5, 3))
    np.testing.assert_array_equal(np.asarray(nnx.merge(graphdef, a, rest)(x)), np.asarray(make()(x)))


def test_jit_split_is_fn_of_the_merged_module_and_compiles_once():
    m = _Two(nnx.Rngs(0))
    x = jnp.arange(6.0).reshape(2, 3)
    fn, state = jit_split(lambda mod, x, k: mod(x) * k, m)
    np.testing.assert_allclose(np.asarray(fn(state, x, 2.0)), np.asarray(m(x) * 2.0), rtol=1e-6)
    # new weights of the same structure reuse the compiled function (the state is an argument)
    other = jax.tree.map(lambda v: v + 1.0, state)
    want = nnx.merge(nnx.graphdef(m), other)(x) * 2.0
    np.testing.assert_allclose(np.asarray(fn(other, x, 2.0)), np.asarray(want), rtol=1e-6)
    assert fn._cache_size() == 1


def _np_attention(q, k, v):
    """float64 softmax(q k^T / sqrt(hd)) v per head: [b, t, h, d] inputs (jax.nn.dot_product_attention's)."""
    logits = np.einsum("bthd,bshd->bhts", q, k) / np.sqrt(q.shape[-1])
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return np.einsum("bhts,bshd->bthd", w, v)


def test_per_sample_on_cpu_equals_float64_attention_and_its_gradient():
    from graft_jax.nnx_utils import per_sample_on_cpu

    rng = np.random.default_rng(0)
    q, k, v = (rng.standard_normal((3, 7, 2, 4)) for _ in range(3))
    f32 = [jnp.asarray(x, jnp.float32) for x in (q, k, v)]
    out = jax.jit(lambda *x: per_sample_on_cpu(jax.nn.dot_product_attention, *x))(*f32)
    np.testing.assert_allclose(np.asarray(out), _np_attention(q, k, v), atol=2e-6)
    # the gradient of sum(out * c) wrt q: central differences of the float64 reference
    c = rng.standard_normal(out.shape)
    g = jax.grad(lambda q: jnp.sum(per_sample_on_cpu(jax.nn.dot_product_attention, q, *f32[1:]) * c))(f32[0])
    eps, idx = 1e-6, (1, 3, 0, 2)
    qp, qm = q.copy(), q.copy()
    qp[idx] += eps
    qm[idx] -= eps
    fd = (np.sum(_np_attention(qp, k, v) * c) - np.sum(_np_attention(qm, k, v) * c)) / (2 * eps)
    assert abs(float(g[idx]) - fd) < 1e-4 * max(1.0, abs(fd))
    one = per_sample_on_cpu(jax.nn.dot_product_attention, *(x[:1] for x in f32))  # batch 1: unmapped
    np.testing.assert_allclose(np.asarray(one), _np_attention(q[:1], k[:1], v[:1]), atol=2e-6)
