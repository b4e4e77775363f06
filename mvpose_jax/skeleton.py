"""The 10-joint MVOR upper-body skeleton: names, order, inference tree, flips, COCO mapping."""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "head",
    "neck",
    "left_shoulder",
    "right_shoulder",
    "left_hip",
    "right_hip",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

HEAD, NECK, LSHO, RSHO, LHIP, RHIP, LELB, RELB, LWRI, RWRI = range(NUM_JOINTS)

ROOT = NECK
#: parent of every joint in the inference tree (-1 at the root, the neck).
PARENTS: np.ndarray = np.array([NECK, -1, NECK, NECK, LSHO, RSHO, LSHO, RSHO, LELB, RELB], np.int32)
#: the 9 inference edges as (parent, child), in a top-down (breadth-first) order.
TREE_EDGES: tuple[tuple[int, int], ...] = (
    (NECK, HEAD),
    (NECK, LSHO),
    (NECK, RSHO),
    (LSHO, LHIP),
    (RSHO, RHIP),
    (LSHO, LELB),
    (RSHO, RELB),
    (LELB, LWRI),
    (RELB, RWRI),
)
#: MVOR's drawing skeleton (0-based), ``categories[0].skeleton`` minus one; includes hip-hip.
DRAW_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 3),
    (3, 7),
    (3, 5),
    (7, 9),
    (1, 2),
    (2, 4),
    (2, 6),
    (6, 8),
    (4, 5),
)
#: joint i of a mirrored skeleton is joint FLIP_PERM[i] of the original.
FLIP_PERM: np.ndarray = np.array([0, 1, 3, 2, 5, 4, 7, 6, 9, 8], np.int32)
#: left/right pairs, left first.
LR_PAIRS: tuple[tuple[int, int], ...] = ((LSHO, RSHO), (LHIP, RHIP), (LELB, RELB), (LWRI, RWRI))

#: part groups of the paper's tables; each maps to the joints it averages.
PCK_GROUPS: dict[str, tuple[int, ...]] = {
    "Head": (HEAD, NECK),
    "Shou": (LSHO, RSHO),
    "Hip": (LHIP, RHIP),
    "Elbo": (LELB, RELB),
    "Wris": (LWRI, RWRI),
}
ERROR3D_GROUPS: dict[str, tuple[int, ...]] = {
    "Head": (HEAD,),
    "Neck": (NECK,),
    "Shld": (LSHO, RSHO),
    "Hip": (LHIP, RHIP),
    "Elbow": (LELB, RELB),
    "Wrist": (LWRI, RWRI),
}

COCO_NAMES: tuple[str, ...] = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
)


def tree_depths() -> np.ndarray:
    """Depth of every joint in the inference tree (root 0), shape (J,)."""
    depth = np.zeros(NUM_JOINTS, np.int32)
    for parent, child in TREE_EDGES:
        depth[child] = depth[parent] + 1
    return depth


def flip_keypoints(kpts: np.ndarray) -> np.ndarray:
    """Exchanges left and right joints along the joint axis (-2 of ``(..., J, D)``)."""
    kpts = np.asarray(kpts)
    if kpts.shape[-2] != NUM_JOINTS:
        raise ValueError(
            f"flip_keypoints: expected {NUM_JOINTS} joints on axis -2, got shape {kpts.shape}"
        )
    return kpts[..., FLIP_PERM, :]


#: MVOR joint → its COCO-17 index, for the joints both skeletons have (not head, neck).
_COCO_OF_JOINT: dict[int, int] = {
    LSHO: COCO_NAMES.index("left_shoulder"),
    RSHO: COCO_NAMES.index("right_shoulder"),
    LHIP: COCO_NAMES.index("left_hip"),
    RHIP: COCO_NAMES.index("right_hip"),
    LELB: COCO_NAMES.index("left_elbow"),
    RELB: COCO_NAMES.index("right_elbow"),
    LWRI: COCO_NAMES.index("left_wrist"),
    RWRI: COCO_NAMES.index("right_wrist"),
}
#: where the MVOR head is written among the COCO joints: both eyes (their mid-point is the
#: head that MVOR's script reads back) and the nose.
_COCO_HEAD = tuple(COCO_NAMES.index(n) for n in ("nose", "left_eye", "right_eye"))


def mvor10_to_coco17(joints: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The 10 MVOR joints as COCO-17 (x, y, v), read back by :func:`coco17_to_mvor10`.

    The head goes to the nose and both eyes, so MVOR's script (head = mid-point of the
    eyes) reads it unchanged; the eight limb joints map directly; ears, knees and ankles
    and every absent joint are (0, 0, 0) (MVOR's "absent"); present joints get v = 2. COCO
    has no neck: MVOR's script puts it at the shoulders' mid-point, so a predicted neck is
    not carried.

    Args:
      joints: (10, 2) or (N, 10, 2) pixels (a trailing third column is ignored).
      valid: (10,) or (N, 10) bool; default: every joint present.

    Returns:
      (17, 3) or (N, 17, 3) float array.
    """
    joints = np.asarray(joints, np.float64)
    single = joints.ndim == 2
    if single:
        joints = joints[None]
    if joints.ndim != 3 or joints.shape[1] != NUM_JOINTS or joints.shape[2] < 2:
        raise ValueError(f"mvor10_to_coco17: expected (10, 2) or (N, 10, 2), got {joints.shape}")
    ok = np.ones(joints.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    if ok.ndim == 1:
        ok = ok[None]
    if ok.shape != joints.shape[:2]:
        raise ValueError(f"mvor10_to_coco17: valid {ok.shape} for joints {joints.shape}")
    out = np.zeros((joints.shape[0], len(COCO_NAMES), 3))
    for j, ci in [(HEAD, ci) for ci in _COCO_HEAD] + list(_COCO_OF_JOINT.items()):
        out[:, ci, :2] = np.where(ok[:, j, None], joints[:, j, :2], 0.0)
        out[:, ci, 2] = np.where(ok[:, j], 2.0, 0.0)
    return out[0] if single else out


def coco17_to_mvor10(coco: np.ndarray) -> np.ndarray:
    """Converts COCO-17 keypoints to the 10 MVOR joints, as MVOR's evaluation does.

    Head: the mean of both eyes, else both ears, else the nose, else the right eye, the left
    eye, the right ear, the left ear (MVOR's order). Neck: the mid-point of both shoulders,
    else the right shoulder, else the left one. A joint is present when its visibility is > 0.

    Args:
      coco: (17, 3) or (N, 17, 3) array of (x, y, v).

    Returns:
      (10, 3) or (N, 10, 3) float array of (x, y, v); v is 1 where the joint is present and 0
      (with x = y = 0) where it is not.
    """
    coco = np.asarray(coco, np.float64)
    single = coco.ndim == 2
    if single:
        coco = coco[None]
    if coco.ndim != 3 or coco.shape[1:] != (17, 3):
        raise ValueError(f"coco17_to_mvor10: expected (17, 3) or (N, 17, 3), got {coco.shape}")
    out = np.zeros((coco.shape[0], NUM_JOINTS, 3))
    c = {name: i for i, name in enumerate(COCO_NAMES)}
    direct = _COCO_OF_JOINT
    for n, person in enumerate(coco):
        present = person[:, 2] > 0

        def mean_of(*idx, person=person, present=present):
            if all(present[i] for i in idx):
                return np.append(person[list(idx), :2].mean(0), 1.0)
            return None

        for j, ci in direct.items():
            if present[ci]:
                out[n, j] = (*person[ci, :2], 1.0)
        head_rules = (
            (c["left_eye"], c["right_eye"]),
            (c["left_ear"], c["right_ear"]),
            (c["nose"],),
            (c["right_eye"],),
            (c["left_eye"],),
            (c["right_ear"],),
            (c["left_ear"],),
        )
        for rule in head_rules:
            h = mean_of(*rule)
            if h is not None:
                out[n, HEAD] = h
                break
        for rule in (
            (c["left_shoulder"], c["right_shoulder"]),
            (c["right_shoulder"],),
            (c["left_shoulder"],),
        ):
            nk = mean_of(*rule)
            if nk is not None:
                out[n, NECK] = nk
                break
    return out[0] if single else out
