"""An evaluation episode as a rerun recording (episode.rrd), and PCA colours of bank tokens.

Per time step (one per control step where the policy samples a chunk): the three cameras as Transform3D +
Pinhole (OpenCV RDF frame), RGB and depth images, each view's bank as a 3D point cloud at its
back-projected grid points coloured by a PCA of its tokens, the end-effector anchors, and the predicted
action chunk as line strips (one per arm). With the sampler's attention in the frame (a grafted policy:
benchmarks.policy.make_actor(with_attention=True), hosts.sample_attention, the jitted sampler that also
returns it): per grafted block and view an image layer beside the RGB, world/<view>/image/attention/
block_<B> (B the host block), that view's RGB blended with the attention over its bank grid (mean over
heads, action tokens and Euler steps, diagnostics' view_attention; attention_pictures.attention_overlay at
scale 1, colour = attention / uniform on one scale for the episode), and the bank's points again,
world/bank/<view>/attention, coloured by the mean over grafted blocks of that attention.
rerun is optional: `rerun_available()` says whether recording is possible.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from benchmarks.analysis.attention_pictures import PICTURE_CMAP, attention_overlay
from graft_jax.contract import VIEW_NAMES


def rerun_available() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


def pca_colors(features: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """uint8 RGB [n, 3] from the top 3 principal components of features [n, d] (float64 SVD).

    Each component is min-max scaled over the valid rows, so colours compare within one call.
    """
    f = np.asarray(features, np.float64).reshape(-1, np.shape(features)[-1])
    m = np.ones(len(f), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    if not m.any():
        return np.zeros((len(f), 3), np.uint8)
    mu = f[m].mean(0)
    _, _, vt = np.linalg.svd(f[m] - mu, full_matrices=False)
    k = min(3, vt.shape[0])
    proj = np.zeros((len(f), 3))
    proj[:, :k] = (f - mu) @ vt[:k].T
    lo, hi = proj[m].min(0), proj[m].max(0)
    rgb = (proj - lo) / np.where(hi - lo > 1e-12, hi - lo, 1.0)
    rgb = np.clip(rgb, 0.0, 1.0)
    rgb[~m] = 0.0
    return (255 * rgb).astype(np.uint8)


def attention_vmax(frames: Sequence[Mapping[str, Any]]) -> float:
    """The colour scale of an episode's attention layers: the largest attention / uniform (x P) of every
    frame's maps (1.0 when no frame has any)."""
    peaks = [float(np.max(fr["attention"])) * np.shape(fr["attention"])[-1] for fr in frames
             if fr.get("attention") is not None]
    return max(peaks, default=1.0)


def attention_layers(fr: Mapping[str, Any], vmax: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{entity path: (map [gh gw] float32, image [h w 3] uint8)} of one frame: for every grafted block m
    and view v, fr["attention"][m, v] (the sampler's weights [M V P]) on fr["grid_hw"], drawn over
    fr["rgb"][v] by attention_pictures.attention_overlay (scale 1, PICTURE_CMAP, colour max vmax), at
    world/<view>/image/attention/block_<fr["attention_blocks"][m]>; {} without attention."""
    if fr.get("attention") is None:
        return {}
    import matplotlib  # lazy: the [viz] extra, as rerun

    att = np.asarray(fr["attention"], np.float32)
    gh, gw = fr["grid_hw"]
    cmap = matplotlib.colormaps[PICTURE_CMAP]
    out = {}
    for m, blk in enumerate(fr["attention_blocks"]):
        for v in range(att.shape[1]):
            amap = att[m, v].reshape(gh, gw)
            panel = attention_overlay(np.asarray(fr["rgb"][v]), amap, vmax, -1, cmap, scale=1)
            image = np.floor(panel * 255 + 0.5).astype(np.uint8)
            out[f"world/{_view(v)}/image/attention/block_{blk}"] = (amap, image)
    return out


def attention_colors(att: np.ndarray, vmax: float) -> np.ndarray:
    """uint8 RGB [p, 3] of one view's attention [p] (x P / vmax through PICTURE_CMAP)."""
    import matplotlib

    a = np.asarray(att, np.float64)
    rgb = matplotlib.colormaps[PICTURE_CMAP](np.clip(a * len(a) / vmax, 0.0, 1.0))[:, :3]
    return np.floor(rgb * 255 + 0.5).astype(np.uint8)


def _view(v: int) -> str:
    return VIEW_NAMES[v] if v < len(VIEW_NAMES) else f"view{v}"


def record_episode(path: str, frames: Sequence[Mapping[str, Any]], app_id: str = "spatial-graft") -> str:
    """Write frames to `path` (.rrd). Each frame holds numpy arrays:
    rgb [v h w 3] uint8, depth [v h w] metres, K [v 3 3], T_cam_to_world [v 4 4],
    bank_points [v p 3], bank_valid [v p], bank_tokens [v p d], anchors [e 3], chunk [h 8],
    attention [m v p] float32 with attention_blocks [m] (host block indices) and grid_hw (gh, gw)
    (attention_layers); missing keys are skipped. Raises ImportError when rerun is not installed."""
    import rerun as rr  # lazy: optional dependency

    rec = rr.RecordingStream(app_id)
    rec.save(path)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    vmax = attention_vmax(frames)
    for t, fr in enumerate(frames):
        rec.set_time("step", sequence=t)
        for v in range(len(fr["K"])):
            name = _view(v)
            T = np.asarray(fr["T_cam_to_world"][v], np.float64)
            rec.log(f"world/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            h, w = np.shape(fr["rgb"][v])[:2]
            rec.log(
                f"world/{name}/image",
                rr.Pinhole(
                    image_from_camera=np.asarray(fr["K"][v]),
                    width=w,
                    height=h,
                    camera_xyz=rr.ViewCoordinates.RDF,
                ),
            )
            rec.log(f"world/{name}/image/rgb", rr.Image(np.asarray(fr["rgb"][v])))
            if "depth" in fr:
                rec.log(
                    f"world/{name}/image/depth",
                    rr.DepthImage(np.asarray(fr["depth"][v], np.float32), meter=1.0),
                )
            if "bank_points" in fr and "bank_tokens" in fr:
                valid = np.asarray(
                    fr.get("bank_valid", np.ones(np.shape(fr["bank_points"])[:2], bool))[v], bool
                )
                colours = pca_colors(np.asarray(fr["bank_tokens"][v]), valid)
                pts = np.asarray(fr["bank_points"][v])
                rec.log(f"world/bank/{name}", rr.Points3D(pts[valid], colors=colours[valid], radii=0.004))
                if fr.get("attention") is not None:
                    mass = attention_colors(np.asarray(fr["attention"], np.float32)[:, v].mean(0), vmax)
                    rec.log(f"world/bank/{name}/attention",
                            rr.Points3D(pts[valid], colors=mass[valid], radii=0.004))
        for path, (_, image) in attention_layers(fr, vmax).items():
            rec.log(path, rr.Image(image))
        if "anchors" in fr:
            rec.log("world/anchors", rr.Points3D(np.asarray(fr["anchors"]), colors=[255, 200, 0], radii=0.01))
        if "chunk" in fr:
            c = np.asarray(fr["chunk"])  # [h, 8]: left xyz, grip, right xyz, grip
            rec.log(
                "world/chunk",
                rr.LineStrips3D([c[:, 0:3], c[:, 4:7]], colors=[[80, 160, 255], [255, 90, 90]], radii=0.003),
            )
    rec.flush()
    return path
