"""Cameras, rigs and the geometry between pixels, depth and the room."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera with optional distortion.

    Attributes:
      focal: (..., 2) (fx, fy) in pixels.
      principal: (..., 2) (cx, cy) in pixels.
      dist: (..., 5) distortion (k1, k2, k3, p1, p2).
      cam_from_world: (..., 4, 4) rigid transform, millimetres.
      width, height: image size in pixels (static).
    """

    focal: jax.Array
    principal: jax.Array
    dist: jax.Array
    cam_from_world: jax.Array
    width: int = dataclasses.field(metadata=dict(static=True), default=640)
    height: int = dataclasses.field(metadata=dict(static=True), default=480)

    @property
    def world_from_cam(self) -> jax.Array:
        return invert_rigid(self.cam_from_world)

    @property
    def center(self) -> jax.Array:
        """(..., 3) optical centre in the world frame, mm."""
        return self.world_from_cam[..., :3, 3]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rig:
    """V synchronised cameras; every array field has a leading V axis.

    Attributes:
      cameras: a :class:`Camera` whose arrays are stacked over views (V, ...).
      world_from_ref: (4, 4) transform from the reference camera's frame (MVOR's camera 1)
        to the world (room) frame.
    """

    cameras: Camera
    world_from_ref: jax.Array

    @property
    def num_views(self) -> int:
        return int(self.cameras.focal.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of every view."""
        return self.cameras.height, self.cameras.width

    def camera(self, v: int) -> Camera:
        return jax.tree.map(lambda x: x[v], self.cameras)

    @property
    def ref_from_world(self) -> jax.Array:
        return invert_rigid(self.world_from_ref)


def _check_rigid(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: transform has non-finite entries")
    if abs(np.linalg.det(T[:3, :3])) < 1e-6 or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(
            f"{what}: transform is not invertible (det of rotation "
            f"{np.linalg.det(T[:3, :3]):.3g}, last row {T[3].tolist()})"
        )
    return T


def make_camera(
    focal, principal, cam_from_world, *, dist=None, width: int = 640, height: int = 480
) -> Camera:
    """Builds a validated :class:`Camera` from host values (float32 arrays inside)."""
    focal = np.asarray(focal, np.float64).reshape(-1)
    principal = np.asarray(principal, np.float64).reshape(-1)
    if focal.shape != (2,) or principal.shape != (2,):
        raise ValueError(
            f"make_camera: focal and principal must have 2 values, got "
            f"{focal.shape} and {principal.shape}"
        )
    if not (np.all(np.isfinite(focal)) and np.all(focal > 0)):
        raise ValueError(f"make_camera: focal lengths must be finite and > 0, got {focal}")
    if not np.all(np.isfinite(principal)):
        raise ValueError(f"make_camera: principal point is not finite: {principal}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64).reshape(-1)
    if dist.shape != (5,) or not np.all(np.isfinite(dist)):
        raise ValueError(f"make_camera: expected 5 finite distortion coefficients, got {dist}")
    T = _check_rigid(cam_from_world, "make_camera cam_from_world")
    if width <= 0 or height <= 0:
        raise ValueError(f"make_camera: bad image size {width}x{height}")
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Camera(f32(focal), f32(principal), f32(dist), f32(T), int(width), int(height))


def make_rig(cameras: list[Camera], world_from_ref=None) -> Rig:
    """Stacks cameras of one image size into a :class:`Rig`.

    Args:
      cameras: V cameras.
      world_from_ref: (4, 4) reference-camera-to-world transform; defaults to the first
        camera's ``world_from_cam``.
    """
    if not cameras:
        raise ValueError("make_rig: no cameras")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"make_rig: cameras have different image sizes {sorted(sizes)}")
    if world_from_ref is None:
        world_from_ref = np.asarray(cameras[0].world_from_cam, np.float64)
    world_from_ref = _check_rigid(world_from_ref, "make_rig world_from_ref")
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *cameras)
    return Rig(stacked, jnp.asarray(world_from_ref, jnp.float32))


def _check_last(x, n: int, what: str) -> None:
    """Trace-time shape check: ``x.shape[-1] == n``."""
    shape = jnp.shape(x)
    if len(shape) == 0 or shape[-1] != n:
        raise ValueError(f"{what}: expected a trailing axis of size {n}, got shape {shape}")


def invert_rigid(T: jax.Array) -> jax.Array:
    """Inverse of (..., 4, 4) rigid transforms (rotation transposed)."""
    if jnp.shape(T)[-2:] != (4, 4):
        raise ValueError(f"invert_rigid: expected (..., 4, 4) transforms, got {jnp.shape(T)}")
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    ti = -jnp.einsum("...ij,...j->...i", Rt, t)
    top = jnp.concatenate([Rt, ti[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], T.dtype), T.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def transform_points(T: jax.Array, points: jax.Array) -> jax.Array:
    """Applies a (4, 4) transform to points (..., 3)."""
    if jnp.shape(T) != (4, 4):
        raise ValueError(
            f"transform_points: expected a (4, 4) transform, got {jnp.shape(T)} "
            f"(vmap over stacked transforms)"
        )
    _check_last(points, 3, "transform_points points")
    return jnp.einsum("ij,...j->...i", T[:3, :3], points) + T[:3, 3]


def world_to_camera(cam: Camera, points: jax.Array) -> jax.Array:
    """Room-frame points (..., 3) mm → camera-frame points (..., 3) mm."""
    return transform_points(cam.cam_from_world, points)


def camera_to_world(cam: Camera, points: jax.Array) -> jax.Array:
    """Camera-frame points (..., 3) mm → room-frame points (..., 3) mm."""
    return transform_points(invert_rigid(cam.cam_from_world), points)


def ref_to_world(rig: Rig, points: jax.Array) -> jax.Array:
    """Reference-camera (MVOR camera 1) frame (..., 3) → room frame (..., 3)."""
    return transform_points(rig.world_from_ref, points)


def world_to_ref(rig: Rig, points: jax.Array) -> jax.Array:
    """Room frame (..., 3) → reference-camera (MVOR camera 1) frame (..., 3)."""
    return transform_points(invert_rigid(rig.world_from_ref), points)


def distort_normalized(dist: jax.Array, xy: jax.Array) -> jax.Array:
    """Applies (k1, k2, k3, p1, p2) distortion to normalised image coordinates (..., 2)."""
    _check_last(xy, 2, "distort_normalized xy")
    k1, k2, k3, p1, p2 = (dist[..., i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def undistort_normalized(dist: jax.Array, xy_d: jax.Array, iters: int = 20) -> jax.Array:
    """Inverts :func:`distort_normalized` by Newton's method, (..., 2) → (..., 2).

    Newton steps on the 2x2 Jacobian of the distortion converge in a few iterations even
    for MVOR's strong sixth-order radial terms, where a plain fixed-point iteration
    diverges near the image corners. Starts from the distorted coordinates; where the
    Jacobian is singular the point stays where it is.
    """
    _check_last(xy_d, 2, "undistort_normalized xy_d")
    k1, k2, k3, p1, p2 = (dist[..., i] for i in range(5))

    def body(_, xy):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        d_radial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[..., 1]
        jxx = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x
        jxy = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y
        jyy = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x
        det = jxx * jyy - jxy * jxy
        ok = jnp.abs(det) > 1e-12
        det = jnp.where(ok, det, 1.0)
        dx = jnp.where(ok, (jyy * fx - jxy * fy) / det, 0.0)
        dy = jnp.where(ok, (jxx * fy - jxy * fx) / det, 0.0)
        return jnp.stack([x - dx, y - dy], -1)

    return jax.lax.fori_loop(0, iters, body, xy_d)


def project_camera_points(cam: Camera, points_cam: jax.Array, *, distort: bool = False):
    """Projects camera-frame points.

    Args:
      cam: the camera.
      points_cam: (..., 3) camera-frame points, mm.
      distort: apply the distortion model.

    Returns:
      uv (..., 2) pixels and z (..., ) mm. Points with z <= 0 get uv = -1e6 (outside every
      image) so they never alias to a valid pixel.
    """
    _check_last(points_cam, 3, "project points")
    z = points_cam[..., 2]
    safe_z = jnp.where(z > 1e-6, z, 1.0)
    xy = points_cam[..., :2] / safe_z[..., None]
    if distort:
        xy = distort_normalized(cam.dist, xy)
    uv = xy * cam.focal + cam.principal
    uv = jnp.where((z > 1e-6)[..., None], uv, -1e6)
    return uv, z


def project(cam: Camera, points_world: jax.Array, *, distort: bool = False):
    """Projects room-frame points (..., 3) mm → (uv (..., 2), z (...)) in camera ``cam``."""
    return project_camera_points(cam, world_to_camera(cam, points_world), distort=distort)


def backproject(cam: Camera, uv: jax.Array, depth: jax.Array, *, distort: bool = False):
    """Back-projects pixels with depth to camera-frame points.

    Args:
      uv: (..., 2) pixel coordinates.
      depth: (...) z in mm (the value of a depth image).
      distort: treat ``uv`` as distorted pixels and undistort first.

    Returns:
      (..., 3) camera-frame points, mm.
    """
    _check_last(uv, 2, "backproject uv")
    if jnp.shape(depth) != jnp.shape(uv)[:-1]:
        raise ValueError(
            f"backproject: depth shape {jnp.shape(depth)} must equal uv shape "
            f"without its last axis {jnp.shape(uv)[:-1]}"
        )
    xy = (uv - cam.principal) / cam.focal
    if distort:
        xy = undistort_normalized(cam.dist, xy)
    depth = jnp.asarray(depth, jnp.float32)
    return jnp.concatenate([xy * depth[..., None], depth[..., None]], axis=-1)


def undistort_pixels(cam: Camera, uv: jax.Array) -> jax.Array:
    """Distorted pixel coordinates (..., 2) → ideal pinhole pixel coordinates (..., 2)."""
    _check_last(uv, 2, "undistort_pixels uv")
    xy = undistort_normalized(cam.dist, (uv - cam.principal) / cam.focal)
    return xy * cam.focal + cam.principal


def distort_pixels(cam: Camera, uv: jax.Array) -> jax.Array:
    """Ideal pinhole pixel coordinates (..., 2) → distorted pixel coordinates (..., 2)."""
    _check_last(uv, 2, "distort_pixels uv")
    xy = distort_normalized(cam.dist, (uv - cam.principal) / cam.focal)
    return xy * cam.focal + cam.principal


def undistort_image(cam: Camera, image: jax.Array, *, order: int = 1, cval: float = 0.0):
    """Resamples a distorted image to the ideal pinhole camera with the same intrinsics.

    Output pixel p takes the input value at ``distort_pixels(cam, p)``, so that
    ``project(cam, X, distort=False)`` of the output equals ``project(cam, X, distort=True)``
    of the input.

    Args:
      cam: the camera (its ``dist`` describes ``image``).
      image: (H, W) or (H, W, C) image of the camera's size.
      order: 1 bilinear (colour), 0 nearest (depth: never blends readings of different
        surfaces; zeros stay "no reading").
      cval: value outside the input image.

    Returns:
      Image of the same shape and dtype (integer images are rounded and clipped).
    """
    image = jnp.asarray(image)
    if image.ndim not in (2, 3) or image.shape[:2] != (cam.height, cam.width):
        raise ValueError(
            f"undistort_image: expected ({cam.height}, {cam.width}) or "
            f"({cam.height}, {cam.width}, C) image, got {image.shape}"
        )
    if order not in (0, 1):
        raise ValueError(f"undistort_image: order must be 0 or 1, got {order}")
    h, w = image.shape[:2]
    vv, uu = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    src = distort_pixels(cam, jnp.stack([uu, vv], -1))
    coords = [src[..., 1], src[..., 0]]
    planes = image[..., None] if image.ndim == 2 else image
    sample = lambda plane: jax.scipy.ndimage.map_coordinates(
        plane.astype(jnp.float32), coords, order=order, mode="constant", cval=cval
    )
    out = jnp.moveaxis(jax.vmap(sample, in_axes=-1)(planes), 0, -1)
    if image.ndim == 2:
        out = out[..., 0]
    if jnp.issubdtype(image.dtype, jnp.integer):
        info = jnp.iinfo(image.dtype)
        out = jnp.clip(jnp.round(out), info.min, info.max)
    return out.astype(image.dtype)


def depth_to_points(cam: Camera, depth: jax.Array):
    """Back-projects a whole depth image to a camera-frame point cloud.

    Args:
      depth: (H, W) depth, mm, 0 where the sensor gave no reading.

    Returns:
      points (H, W, 3) camera-frame mm, and valid (H, W) bool (depth > 0).
    """
    if jnp.ndim(depth) != 2:
        raise ValueError(
            f"depth_to_points: expected an (H, W) depth image, got shape {jnp.shape(depth)}"
        )
    h, w = depth.shape
    vv, uu = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    pts = backproject(cam, jnp.stack([uu, vv], -1), depth)
    return pts, depth > 0


def in_image_bounds(u, v, width, height, margin=0):
    """(...) bool: pixel coordinates inside [0, W-1] x [0, H-1] (shrunk by ``margin``).

    The one in-image test: NumPy arrays in, NumPy out; JAX arrays in, JAX out (in or out of
    jit); integer pixel indices as well as float coordinates. NaN is outside.

    Args:
      u, v: (...) column and row coordinates, pixels (pixel centres at integers).
      width, height: the image size W, H.
      margin: pixels kept clear of the border.
    """
    return (u >= margin) & (u <= width - 1 - margin) & (v >= margin) & (v <= height - 1 - margin)


def in_image(cam: Camera, uv: jax.Array, margin: float = 0.0) -> jax.Array:
    """(...) bool: pixel coordinates inside [0, W-1] x [0, H-1] (shrunk by ``margin``)."""
    return in_image_bounds(uv[..., 0], uv[..., 1], cam.width, cam.height, margin)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """cam_from_world (4, 4) of a camera at ``eye`` looking at ``target`` (room frame, mm).

    The camera's y axis (image down) points as close to ``-up`` as the view allows.
    """
    eye = np.asarray(eye, np.float64)
    target = np.asarray(target, np.float64)
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    up = np.asarray(up, np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T
