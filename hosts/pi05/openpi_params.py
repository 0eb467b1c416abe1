"""openpi pi0.5 parameters <-> this host's parameters, for any Gemma sizes (dummy, gemma_300m, gemma_2b).

openpi's tree is addressed by its flat NNX state paths joined with '/' (the keys of
tests/data/openpi_pi05_dummy.npz): ``PaliGemma/llm/layers/...`` stacked over depth on
axis 0, suffix ``_1`` for expert 1 (the action expert), and the top-level ``action_in_proj``,
``time_mlp_in``, ``time_mlp_out``, ``action_out_proj``. The host stores the same stacked einsum
layouts, so the mapping is a rename; ``load_openpi`` refuses a tree with missing, extra or misshaped
entries and names each. Not covered: the SigLIP tower (``PaliGemma/img/...``) — the host's image
encoder is a stand-in, so pass ``ignore=("PaliGemma/img/",)`` and it keeps its own weights; the
token embedding table (``PaliGemma/llm/embedder/input_embedding``) is loaded when given, if the
host's vocab_size and trunk width match. Imports nothing of graft_jax or benchmarks.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from hosts.pi05.model import Pi05

LLM = "PaliGemma/llm/"
EMBEDDING = LLM + "embedder/input_embedding"
_EINSUMS = {
    "attn/q_einsum{}/w": "q_einsum",
    "attn/kv_einsum{}/w": "kv_einsum",
    "attn/attn_vec_einsum{}/w": "attn_vec_einsum",
    "mlp{}/gating_einsum": "gating_einsum",
    "mlp{}/linear": "linear",
}
_HEADS = ("action_in_proj", "time_mlp_in", "time_mlp_out", "action_out_proj")


def openpi_mapping(model: Pi05) -> dict[str, tuple[object, str]]:
    """openpi key -> (owner module, attribute) of every mapped host parameter (embedding table included)."""
    m: dict[str, tuple[object, str]] = {}
    for sfx, ex in (("", model.trunk), ("_1", model.expert)):
        for key, attr in _EINSUMS.items():
            m[LLM + "layers/" + key.format(sfx)] = (ex, attr)
    for norm in ("pre_attention_norm", "pre_ffw_norm"):
        m[LLM + f"layers/{norm}/scale"] = (model.trunk, norm)
        m[LLM + f"layers/{norm}_1/Dense_0/kernel"] = (model.expert, norm + "_kernel")
        m[LLM + f"layers/{norm}_1/Dense_0/bias"] = (model.expert, norm + "_bias")
    m[LLM + "final_norm/scale"] = (model.trunk, "final_norm")
    m[LLM + "final_norm_1/Dense_0/kernel"] = (model.expert, "final_norm_kernel")
    m[LLM + "final_norm_1/Dense_0/bias"] = (model.expert, "final_norm_bias")
    for head in _HEADS:
        for leaf in ("kernel", "bias"):
            m[f"{head}/{leaf}"] = (getattr(model, head), leaf)
    m[EMBEDDING] = (model, "input_embedding")
    return m


def load_openpi(model: Pi05, tree: Mapping[str, np.ndarray], *, ignore: tuple[str, ...] = ()) -> None:
    """Write an openpi tree (flat '/' keys, or nested dicts) into the host's parameters, in place.

    Raises ValueError naming every missing key, every extra key (not mapped and not under an
    ``ignore`` prefix) and every entry whose shape differs from the host's; nothing is written then.
    The embedding table is optional (the reference data and action-only checkpoints omit it).
    """
    flat = flatten(tree)
    mapping = openpi_mapping(model)
    required = set(mapping) - {EMBEDDING}
    missing = sorted(required - set(flat))
    extra = sorted(k for k in flat if k not in mapping and not k.startswith(tuple(ignore)))
    misshaped = []
    for k, v in flat.items():
        if k in mapping:
            owner, attr = mapping[k]
            want = tuple(getattr(owner, attr).shape)
            if tuple(np.shape(v)) != want:
                misshaped.append(f"{k}: expected {want}, got {tuple(np.shape(v))}")
    if missing or extra or misshaped:
        parts = (("missing", missing), ("extra", extra), ("misshaped", misshaped))
        raise ValueError(
            "openpi tree does not match the host: "
            + "; ".join(f"{name}: {items}" for name, items in parts if items)
        )
    for k, v in flat.items():
        if k in mapping:
            owner, attr = mapping[k]
            var = getattr(owner, attr)
            var[...] = jnp.asarray(v, var.dtype)


def to_openpi(model: Pi05, *, include_embedding: bool = False) -> dict[str, np.ndarray]:
    """The host's openpi-mapped parameters under openpi's flat keys (numpy, stacked over depth)."""
    out = {}
    for k, (owner, attr) in openpi_mapping(model).items():
        if k == EMBEDDING and not include_embedding:
            continue
        out[k] = np.asarray(getattr(owner, attr)[...])
    return out


def openpi_shapes(model: Pi05, *, include_embedding: bool = False) -> dict[str, tuple[int, ...]]:
    """openpi key -> shape the host expects (works on an nnx.eval_shape'd model: no allocation)."""
    return {
        k: tuple(getattr(o, a).shape)
        for k, (o, a) in openpi_mapping(model).items()
        if include_embedding or k != EMBEDDING
    }


def flatten(tree: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts (e.g. an orbax-restored openpi ``params``) -> flat '/'-joined keys; flat stays flat.

    A leaf wrapped as ``{"value": array}`` (nnx.State pure dicts) is unwrapped.
    """
    flat = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            if set(v) == {"value"} and not isinstance(v["value"], Mapping):
                flat[key] = v["value"]
            else:
                flat.update(flatten(v, key + "/"))
        else:
            flat[key] = v
    return flat
