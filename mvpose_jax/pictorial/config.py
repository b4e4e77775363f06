"""Static configuration of the single-view pictorial-structures model (hashable, jit-static)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from mvpose_jax.detector.inputs import CELL_OFFSET

_MODES = ("3dps", "2dps", "argmax")
DECODINGS = ("nms", "exclusive")


@dataclasses.dataclass(frozen=True)
class PSConfig:
    """Everything that fixes shapes or the code path of inference.

    Model structure (must match the parameters it is used with):
      mode: "3dps" (Eq. 1 with the 3D term), "2dps" (psi without |d3D|) or "argmax" (each
        part at its best candidate, no deformation, no learned weights).
      num_types: m, mixture types per part (the root, the neck, has them too).
      length_anchor: if True the 3D feature is | ||X_i - X_j|| - L_ij | (metres), the deviation
        from the mean training part length L_ij; if False it is the paper's literal
        ||X_i - X_j||.
      disp_scale_px: image displacements dc, dr are measured in units of this many pixels of
        the original image (so dc**2 and dr**2 stay O(1)).

    State space:
      num_candidates: K, local maxima (3x3 max-pool on the stride-8 map) kept per part; the
        state space of a part is K candidates x m types, S = K * m.
      min_score: candidates below this detector score are masked out, except the
        ``min_keep`` best of each part (a part occluded everywhere still gets states).
      min_keep: see ``min_score``.
      subcell: refine each candidate by a parabola fit of the score map along rows/columns.
      virtual_candidates: V, virtual candidates added to each non-root part
        (:func:`mvpose_jax.pictorial.candidates.with_virtual`): a state for a joint the
        detector does not see, at the part's mean offset from each of its parent's V best
        candidates, with detector score ``virtual_score`` and no depth; S = (K + V) * m.
        0 (the default): none.
      virtual_score: see ``virtual_candidates``.

    Geometry of the score maps:
      stride, offset: score cell (r, c) is centred at pixel (stride*c + offset,
        stride*r + offset) of the detector input.
      input_scale: detector input = original image resized by this factor; a detector-input
        pixel p maps to original pixel p / input_scale (the detector's own convention,
        :mod:`mvpose_jax.detector.inputs`).

    Depth:
      median_size: depth at a candidate is the median of the non-zero depths in this odd
        window around its pixel (the masked median filter evaluated at that pixel).
      search_size, search_step: when that window has no reading, the median of the non-zero
        depths on a sparse window of search_size pixels sampled every search_step pixels.
      missing_depth_m: when either joint of an edge still has no depth, the 3D feature takes
        this fixed value (metres), i.e. a fixed penalty learned through w[..., 0].
      max_d3_m: the 3D feature is truncated at this value (metres), so a joint whose depth
        reading falls on the background behind a silhouette edge costs a bounded penalty.
        Set it very large for the untruncated feature.

    Decoding:
      decoding: how several people come out of one max-product model.
        "nms": the ``num_roots`` best root states are decoded in one backtracking pass and
        greedy non-maximum suppression on part boxes keeps the first ``max_people``; two
        skeletons may share a candidate (a neighbour's wrist), and a person whose root
        state ranks below other people's duplicates is never decoded.
        "exclusive": ``max_people`` passes; each decodes the best configuration among the
        candidates that no earlier skeleton uses (exact max-product with those candidates
        masked out), so every candidate serves at most one skeleton. Box suppression still
        applies. Costs one max-product pass per slot.
      max_people: P, skeletons returned per view (validity mask for the rest).
      num_roots: root states decoded by backtracking before suppression (>= max_people;
        "nms" decoding only).
      threshold: root max-marginals below it are not decoded.
      part_box_px: side of the square box around each joint (original pixels).
      nms_overlap: a skeleton is suppressed when its mean part-box IoU with a better kept
        skeleton exceeds this.
      score_eps: detector scores are clipped to [eps, 1 - eps] before the log-odds.

    Limb term (used only when inference is given limb fields):
      limb_samples: points of a (parent, child) segment at which the limb field is read for
        the appearance pairwise term (:func:`mvpose_jax.pictorial.limbs.limb_scores`).
    """

    mode: str = "3dps"
    num_types: int = 3
    length_anchor: bool = True
    disp_scale_px: float = 32.0
    num_candidates: int = 24
    min_score: float = 0.05
    min_keep: int = 3
    subcell: bool = True
    virtual_candidates: int = 0
    virtual_score: float = 0.02
    stride: int = 8
    offset: float = CELL_OFFSET
    input_scale: float = 1.0
    median_size: int = 7
    search_size: int = 25
    search_step: int = 4
    missing_depth_m: float = 0.3
    max_d3_m: float = 1.0
    decoding: str = "nms"
    max_people: int = 8
    num_roots: int = 32
    threshold: float = 0.0
    part_box_px: float = 32.0
    nms_overlap: float = 0.3
    score_eps: float = 1e-4
    limb_samples: int = 10

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"PSConfig.mode must be one of {_MODES}, got {self.mode!r}")
        if self.decoding not in DECODINGS:
            raise ValueError(f"PSConfig.decoding must be one of {DECODINGS}, got {self.decoding!r}")
        for name in (
            "num_types",
            "num_candidates",
            "max_people",
            "num_roots",
            "stride",
            "median_size",
            "search_size",
            "search_step",
            "limb_samples",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PSConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= int(self.virtual_candidates) <= int(self.num_candidates):
            raise ValueError(
                f"PSConfig.virtual_candidates must be in [0, num_candidates="
                f"{self.num_candidates}], got {self.virtual_candidates}"
            )
        if not 0 < self.virtual_score < 1:
            raise ValueError(f"PSConfig.virtual_score must be in (0, 1), got {self.virtual_score}")
        if self.median_size % 2 == 0 or self.search_size % 2 == 0:
            raise ValueError(
                f"PSConfig: median_size and search_size must be odd, got "
                f"{self.median_size} and {self.search_size}"
            )
        if self.num_roots < self.max_people:
            raise ValueError(
                f"PSConfig.num_roots ({self.num_roots}) must be >= max_people ({self.max_people})"
            )
        if not 0 < self.score_eps < 0.5:
            raise ValueError(f"PSConfig.score_eps must be in (0, 0.5), got {self.score_eps}")
        if self.input_scale <= 0 or self.disp_scale_px <= 0 or self.part_box_px <= 0:
            raise ValueError("PSConfig: input_scale, disp_scale_px and part_box_px must be > 0")

    @property
    def use_3d(self) -> bool:
        return self.mode == "3dps"

    @property
    def num_states(self) -> int:
        return (self.num_candidates + self.virtual_candidates) * self.num_types

    @classmethod
    def from_mapping(cls, cfg: Mapping | PSConfig | None) -> PSConfig:
        """Builds a config from a dict / ``ml_collections.ConfigDict`` (unknown keys raise)."""
        if cfg is None:
            return cls()
        if isinstance(cfg, PSConfig):
            return cfg
        items = dict(cfg.items())
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(items) - names)
        if unknown:
            raise ValueError(f"PSConfig: unknown keys {unknown}; known: {sorted(names)}")
        return cls(**items)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def structure(self) -> tuple:
        """The fields that must agree between parameters and the config used with them."""
        return (
            self.mode,
            self.num_types,
            self.length_anchor,
            self.disp_scale_px,
            self.max_d3_m,
            self.missing_depth_m,
        )
