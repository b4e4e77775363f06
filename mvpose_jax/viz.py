"""Figure helpers shared by the experiments, the demo and the notebook (matplotlib)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from mvpose_jax import geometry
from mvpose_jax.detector.inputs import CELL_OFFSET
from mvpose_jax.skeleton import DRAW_EDGES, JOINT_NAMES, NUM_JOINTS

#: one colour per person index (cycled), RGB in [0, 1].
PERSON_COLORS: tuple[tuple[float, float, float], ...] = tuple(
    tuple(float(c) for c in colormaps["tab10"](i)[:3]) for i in range(10)
)


def person_color(i: int) -> tuple[float, float, float]:
    """The colour of person ``i`` (cycled over :data:`PERSON_COLORS`)."""
    return PERSON_COLORS[int(i) % len(PERSON_COLORS)]


def _as_skeletons(joints, valid, dim: int, what: str):
    joints = np.asarray(joints, np.float64)
    if joints.ndim == 2:
        joints = joints[None]
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, dim):
        raise ValueError(
            f"{what}: expected joints of shape (N, {NUM_JOINTS}, {dim}) or "
            f"({NUM_JOINTS}, {dim}), got {joints.shape}"
        )
    if valid is None:
        valid = np.all(np.isfinite(joints), axis=-1)
    else:
        valid = np.asarray(valid, bool)
        if valid.ndim == 1:
            valid = valid[None]
        if valid.shape != joints.shape[:2]:
            raise ValueError(f"{what}: valid has shape {valid.shape}, expected {joints.shape[:2]}")
        valid = valid & np.all(np.isfinite(joints), axis=-1)
    return joints, valid


def project_skeletons(rig, joints_room, valid=None, *, margin: float = 0.0):
    """Projects room-frame skeletons into every view of a rig.

    Args:
      rig: a :class:`mvpose_jax.geometry.Rig` with V cameras.
      joints_room: (N, J, 3) or (J, 3) joints, mm, room frame.
      valid: (N, J) or (J,) bool; None means every finite joint.
      margin: pixels a projection must stay inside the image border.

    Returns:
      uv (V, N, J, 2) float pixels and visible (V, N, J) bool — the joint is valid, in front
      of the camera and inside the image.
    """
    joints, valid = _as_skeletons(joints_room, valid, 3, "project_skeletons")
    pts = np.where(valid[..., None], joints, 0.0)
    uvs, vis = [], []
    for v in range(rig.num_views):
        cam = rig.camera(v)
        uv, z = geometry.project(cam, pts.astype(np.float32))
        inside = geometry.in_image(cam, uv, margin)
        uvs.append(np.asarray(uv, np.float64))
        vis.append(np.asarray(inside & (z > 0), bool) & valid)
    return np.stack(uvs), np.stack(vis)


def draw_skeleton_2d(
    ax,
    uv,
    valid=None,
    *,
    color=None,
    edges=DRAW_EDGES,
    linewidth: float = 2.0,
    markersize: float = 4.0,
    label: str | None = None,
) -> None:
    """Draws one 2D skeleton on a matplotlib axes (image coordinates: u right, v down).

    Args:
      ax: the axes.
      uv: (J, 2) pixel coordinates (u, v).
      valid: (J,) bool; invalid joints and the limbs touching them are not drawn.
      color: any matplotlib colour; defaults to the first person colour.
      edges: limbs as (i, j) joint pairs; MVOR's drawing skeleton by default.
      label: legend label (put on the first drawn limb or joint).
    """
    joints, ok = _as_skeletons(uv, valid, 2, "draw_skeleton_2d")
    joints, ok = joints[0], ok[0]
    color = person_color(0) if color is None else color
    for i, j in edges:
        if ok[i] and ok[j]:
            ax.plot(
                [joints[i, 0], joints[j, 0]],
                [joints[i, 1], joints[j, 1]],
                "-",
                color=color,
                linewidth=linewidth,
                label=label,
            )
            label = None
    if ok.any():
        ax.plot(joints[ok, 0], joints[ok, 1], "o", color=color, markersize=markersize, label=label)


def overlay_views(
    images,
    skeletons_uv=None,
    *,
    valid=None,
    colors=None,
    titles=None,
    ncols: int | None = None,
    panel_size: float = 4.0,
) -> Figure:
    """Draws 2D skeletons over the images of several views.

    Args:
      images: (V, H, W, 3) uint8/float RGB or (V, H, W) grey/depth, or a list of V such
        arrays (None for a view without an image: a blank panel).
      skeletons_uv: per view, (N_v, J, 2) pixel coordinates, or a (V, N, J, 2) array (e.g. from
        :func:`project_skeletons`); None draws the images only.
      valid: per view, (N_v, J) bool (same layout as ``skeletons_uv``); None = all finite.
      colors: per skeleton index n, a colour; defaults to :func:`person_color` (n), so the
        same person keeps its colour across views when indexed consistently.
      titles: V panel titles.
      ncols: panels per row (default: all in one row).

    Returns:
      The figure.
    """
    images = list(images)
    nv = len(images)
    if nv == 0:
        raise ValueError("overlay_views: no images")
    if skeletons_uv is not None and len(skeletons_uv) != nv:
        raise ValueError(f"overlay_views: {nv} images but skeletons for {len(skeletons_uv)} views")
    if valid is not None and (skeletons_uv is None or len(valid) != nv):
        raise ValueError("overlay_views: valid must have one entry per view of skeletons_uv")
    if titles is not None and len(titles) != nv:
        raise ValueError(f"overlay_views: {nv} images but {len(titles)} titles")
    ncols = nv if ncols is None else max(1, min(int(ncols), nv))
    nrows = -(-nv // ncols)
    fig = Figure(figsize=(panel_size * ncols, panel_size * 0.75 * nrows + 0.3), dpi=100)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for v in range(len(axes)):
        ax = axes[v]
        ax.set_axis_off()
        if v >= nv:
            continue
        img = images[v]
        if img is not None:
            img = np.asarray(img)
            if img.ndim == 2:
                ax.imshow(img, cmap="gray")
            elif img.ndim == 3 and img.shape[-1] in (3, 4):
                ax.imshow(img)
            else:
                raise ValueError(
                    f"overlay_views: view {v} image has shape {img.shape}; expected "
                    "(H, W), (H, W, 3) or (H, W, 4)"
                )
        if skeletons_uv is not None and skeletons_uv[v] is not None and len(skeletons_uv[v]):
            sk = np.asarray(skeletons_uv[v], np.float64)
            vv = None if valid is None else np.asarray(valid[v], bool)
            sk, vv = _as_skeletons(sk, vv, 2, f"overlay_views view {v}")
            for n in range(sk.shape[0]):
                c = colors[n % len(colors)] if colors is not None else person_color(n)
                draw_skeleton_2d(ax, sk[n], vv[n], color=c)
        if img is not None:
            h, w = np.asarray(img).shape[:2]
            ax.set_xlim(-0.5, w - 0.5)
            ax.set_ylim(h - 0.5, -0.5)
        if titles is not None:
            ax.set_title(str(titles[v]), fontsize=10)
    fig.tight_layout()
    return fig


def plot_skeletons_3d(
    joints,
    valid=None,
    *,
    colors=None,
    labels=None,
    styles=None,
    rig=None,
    edges=DRAW_EDGES,
    title: str | None = None,
    elev: float = 25.0,
    azim: float = -60.0,
    ax=None,
) -> Figure:
    """A 3D plot of skeletons in millimetres (room frame when ``rig`` is given).

    Args:
      joints: (N, J, 3) or (J, 3), mm.
      valid: (N, J) or (J,) bool; None = all finite.
      colors: N colours (default :func:`person_color`).
      labels: N legend labels (None = no legend).
      styles: N matplotlib line styles (e.g. "-" for predictions, "--" for ground truth).
      rig: draws each camera's centre and viewing direction when given.
      ax: an existing 3D axes to draw into; a new figure otherwise.

    Returns:
      The figure.
    """
    pts, ok = _as_skeletons(joints, valid, 3, "plot_skeletons_3d")
    n = pts.shape[0]
    for name, seq in (("colors", colors), ("labels", labels), ("styles", styles)):
        if seq is not None and len(seq) != n:
            raise ValueError(f"plot_skeletons_3d: {n} skeletons but {len(seq)} {name}")
    if ax is None:
        fig = Figure(figsize=(6, 5), dpi=100)
        ax = fig.add_subplot(projection="3d")
    else:
        fig = ax.figure
    for k in range(n):
        c = colors[k] if colors is not None else person_color(k)
        ls = styles[k] if styles is not None else "-"
        lab = labels[k] if labels is not None else None
        for i, j in edges:
            if ok[k, i] and ok[k, j]:
                ax.plot(*zip(pts[k, i], pts[k, j]), ls, color=c, linewidth=2, label=lab)
                lab = None
        if ok[k].any():
            ax.scatter(*pts[k, ok[k]].T, color=c, s=10, label=lab)
    everything = [pts[ok]]
    if rig is not None:
        w_from_c = np.asarray(rig.cameras.world_from_cam, np.float64)
        centers = w_from_c[:, :3, 3]
        axes_z = w_from_c[:, :3, 2]
        for v in range(rig.num_views):
            ax.scatter(*centers[v], color="k", marker="^", s=30)
            tip = centers[v] + 500.0 * axes_z[v]
            ax.plot(*zip(centers[v], tip), "k-", linewidth=1)
            ax.text(*centers[v], f" cam{v + 1}", fontsize=8)
        everything.append(centers)
    allp = (
        np.concatenate([e for e in everything if e.size], 0)
        if any(e.size for e in everything)
        else np.zeros((1, 3))
    )
    lo, hi = allp.min(0), allp.max(0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 300.0)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.view_init(elev=elev, azim=azim)
    if title:
        ax.set_title(title)
    if labels is not None:
        ax.legend(fontsize=8, loc="upper left")
    return fig


def plot_pr_curves(
    curves: Mapping[str, Mapping], *, title: str = "Precision–recall", ax=None
) -> Figure:
    """Precision–recall curves.

    Args:
      curves: name → {"recall": (K,), "precision": (K,), optional "ap": float}; the legend
        shows the AP when given.

    Returns:
      The figure.
    """
    if not curves:
        raise ValueError("plot_pr_curves: no curves")
    if ax is None:
        fig = Figure(figsize=(5, 4), dpi=100)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    for k, (name, c) in enumerate(curves.items()):
        for key in ("recall", "precision"):
            if key not in c:
                raise ValueError(f"plot_pr_curves: curve {name!r} has no {key!r}")
        r = np.asarray(c["recall"], np.float64).ravel()
        p = np.asarray(c["precision"], np.float64).ravel()
        if r.shape != p.shape:
            raise ValueError(
                f"plot_pr_curves: curve {name!r}: recall {r.shape} and precision {p.shape} differ"
            )
        lab = name if c.get("ap") is None else f"{name} (AP {100 * float(c['ap']):.1f})"
        ax.plot(r, p, "-", color=person_color(k), linewidth=2, label=lab)
    ax.set_xlim(0, 1.0)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=9)
    return fig


def plot_curves(
    x,
    ys: Mapping[str, Sequence[float]],
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    logx: bool = False,
    logy: bool = False,
    ax=None,
) -> Figure:
    """Several y(x) curves on one axes (accuracy vs layers, time vs people, ...).

    Args:
      x: (K,) values.
      ys: name → (K,) values (NaN points are skipped by matplotlib).

    Returns:
      The figure.
    """
    x = np.asarray(x, np.float64).ravel()
    if not ys:
        raise ValueError("plot_curves: no curves")
    if ax is None:
        fig = Figure(figsize=(5, 4), dpi=100)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    for k, (name, y) in enumerate(ys.items()):
        y = np.asarray(y, np.float64).ravel()
        if y.shape != x.shape:
            raise ValueError(
                f"plot_curves: curve {name!r} has {y.shape[0]} values for {x.shape[0]} x values"
            )
        ax.plot(x, y, "o-", color=person_color(k), label=name)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    return fig


def plot_heatmap(
    values,
    *,
    row_labels=None,
    col_labels=None,
    xlabel: str = "",
    ylabel: str = "",
    title: str = "",
    cmap: str = "viridis",
    fmt: str = "{:.1f}",
    annotate: bool = True,
    mark_min: bool = False,
    ax=None,
) -> Figure:
    """A labelled heat map of a (R, C) grid (e.g. mean 3D error over a λ1 × λ2 sweep).

    Args:
      values: (R, C) floats.
      row_labels, col_labels: R and C tick labels.
      mark_min: outline the smallest finite cell.

    Returns:
      The figure.
    """
    vals = np.asarray(values, np.float64)
    if vals.ndim != 2 or vals.size == 0:
        raise ValueError(f"plot_heatmap: expected a non-empty (R, C) grid, got {vals.shape}")
    if row_labels is not None and len(row_labels) != vals.shape[0]:
        raise ValueError(f"plot_heatmap: {vals.shape[0]} rows but {len(row_labels)} labels")
    if col_labels is not None and len(col_labels) != vals.shape[1]:
        raise ValueError(f"plot_heatmap: {vals.shape[1]} columns but {len(col_labels)} labels")
    if ax is None:
        fig = Figure(figsize=(1.0 + 0.6 * vals.shape[1], 1.0 + 0.5 * vals.shape[0]), dpi=100)
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    im = ax.imshow(vals, cmap=cmap, origin="upper", aspect="auto")
    fig.colorbar(im, ax=ax)
    if row_labels is not None:
        ax.set_yticks(range(vals.shape[0]), [str(r) for r in row_labels])
    if col_labels is not None:
        ax.set_xticks(range(vals.shape[1]), [str(c) for c in col_labels])
    if annotate and vals.size <= 400:
        for r in range(vals.shape[0]):
            for c in range(vals.shape[1]):
                if np.isfinite(vals[r, c]):
                    ax.text(
                        c,
                        r,
                        fmt.format(vals[r, c]),
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="w",
                    )
    if mark_min and np.isfinite(vals).any():
        r, c = np.unravel_index(np.nanargmin(np.where(np.isfinite(vals), vals, np.nan)), vals.shape)
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, edgecolor="r", linewidth=2))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    return fig


def plot_score_maps(
    scores,
    *,
    image=None,
    stride: int = 8,
    offset: float = CELL_OFFSET,
    names: Sequence[str] = JOINT_NAMES,
    ncols: int = 5,
    panel_size: float = 2.5,
) -> Figure:
    """Part score maps, one panel per part, optionally over the input image.

    Args:
      scores: (J, h, w) in [0, 1].
      image: optional (H, W, 3) or (H, W) image; the maps are drawn over it with cell (r, c)
        centred at pixel (stride * c + offset, stride * r + offset), the detector's mapping.
      names: J panel titles.

    Returns:
      The figure.
    """
    s = np.asarray(scores, np.float64)
    if s.ndim != 3:
        raise ValueError(f"plot_score_maps: expected (J, h, w), got {s.shape}")
    if len(names) != s.shape[0]:
        raise ValueError(f"plot_score_maps: {s.shape[0]} maps but {len(names)} names")
    nj = s.shape[0]
    ncols = max(1, min(ncols, nj))
    nrows = -(-nj // ncols)
    fig = Figure(figsize=(panel_size * ncols, panel_size * 0.8 * nrows), dpi=100)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    h, w = s.shape[1:]
    half = stride / 2.0
    extent = (
        offset - half,
        stride * (w - 1) + offset + half,
        stride * (h - 1) + offset + half,
        offset - half,
    )
    for k, ax in enumerate(axes):
        ax.set_axis_off()
        if k >= nj:
            continue
        if image is not None:
            img = np.asarray(image)
            ax.imshow(img, cmap=None if img.ndim == 3 else "gray")
            ax.imshow(
                s[k], cmap="jet", alpha=0.5, vmin=0, vmax=1, extent=extent, interpolation="nearest"
            )
            ax.set_xlim(-0.5, img.shape[1] - 0.5)
            ax.set_ylim(img.shape[0] - 0.5, -0.5)
        else:
            ax.imshow(s[k], cmap="jet", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(f"{names[k]} (max {s[k].max():.2f})", fontsize=8)
    fig.tight_layout()
    return fig


def depth_to_rgb(depth, *, max_mm: float | None = None, cmap: str = "turbo") -> np.ndarray:
    """Colour-maps a depth image; missing readings (0) are black.

    Args:
      depth: (H, W) depth in mm (0 = no reading).
      max_mm: the depth mapped to the top of the colour map (default: the largest reading).

    Returns:
      (H, W, 3) uint8 RGB.
    """
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth_to_rgb: expected (H, W), got {d.shape}")
    valid = d > 0
    top = float(max_mm) if max_mm is not None else (float(d[valid].max()) if valid.any() else 1.0)
    lo = float(d[valid].min()) if valid.any() else 0.0
    t = np.clip((d - lo) / max(top - lo, 1e-9), 0.0, 1.0)
    rgb = (colormaps[cmap](t)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def figure_to_array(fig: Figure) -> np.ndarray:
    """Renders a figure to an (H, W, 3) uint8 RGB array (for tests and contact sheets)."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def save_figure(fig: Figure, path, *, dpi: int = 100) -> str:
    """Saves a figure (creating parent folders) and returns the path as a string."""
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path
