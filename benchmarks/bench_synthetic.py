"""Synthetic OR renderer throughput: multi-view frames per second (``make bench``).

Measures, on pre-sampled scenes (default config, 3 views):

* the tile-culled renderer (ray cast + shading + sensor model) at 640 x 480 against the
  people count (0, 1, 2, 4, 6 clinicians plus patient and equipment), and at 6 people
  against the resolution (160 x 120, 320 x 240, 640 x 480);
* the whole generator per frame (scene sampling + render + ground truth, no PNG writing);
* a dense peer: the same intersection kernel evaluated for every (pixel, primitive) pair
  without culling, at 320 x 240 (one frame; it is what the culling saves).

Target: >= 5 frames/s for 3 views at 640 x 480 with up to 6 people on the 2-core machine.
Each timing is the median over scenes after one warm-up render per scene (compilation is
excluded and reported separately). The machine's load average and the process CPU time
per frame are recorded too, since the 2 cores are shared with other work.

    python -m benchmarks.run_all --only bench_synthetic
"""

from __future__ import annotations

import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.machine import write_json
from configs.synthetic import get_config
from mvpose_jax.data.synthetic import generate as G
from mvpose_jax.data.synthetic import render as R
from mvpose_jax.data.synthetic import scene as S
from mvpose_jax.data.synthetic.cameras import scale_rig

PEOPLE = (0, 1, 2, 4, 6)
SIZES = ((160, 120), (320, 240), (640, 480))
SCENES_PER_POINT = 2
TARGET_FPS = 5.0


def _scenes(cfg, rig, n_people, count, seed0):
    out = []
    for s in range(count):
        rng = np.random.default_rng([seed0, n_people, s])
        out.append(
            S.sample_scene(
                rng, cfg, num_people=n_people, cameras=np.asarray(rig.cameras.center, np.float64)
            )
        )
    return out


def _time_render(samples, rig, cfg, reps=2):
    key = jax.random.key(0)
    t0 = time.perf_counter()
    for s in samples:  # warm-up: compiles every pair-bucket size used below
        G.render_scene(s, rig, key, cfg)
    warm = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(reps):
        for s in samples:
            t, c = time.perf_counter(), time.process_time()
            G.render_scene(s, rig, key, cfg)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return float(np.median(times)), warm, float(np.median(cpu))


def _dense_depth(scene, rig):
    """Nearest hit for every pixel and primitive, no culling (lax.map over primitives)."""
    prims = scene.primitives
    h, w = rig.image_size
    vv, uu = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij"
    )
    cams = rig.cameras
    m, o = R._camera_local_maps(
        cams.cam_from_world,
        jnp.asarray(prims.center, jnp.float32),
        jnp.asarray(prims.rotation, jnp.float32),
        jnp.asarray(prims.scale, jnp.float32),
    )
    dx = (uu[None] - cams.principal[:, 0, None, None]) / cams.focal[:, 0, None, None]
    dy = (vv[None] - cams.principal[:, 1, None, None]) / cams.focal[:, 1, None, None]
    kind = jnp.asarray(prims.kind)
    half = jnp.asarray(prims.half_length, jnp.float32)

    @jax.jit
    def run(m, o, kind, half, dx, dy):
        def one(args):
            mk, ok, kk, hk = args  # (V,3,3), (V,3)
            d = [
                mk[:, i, 0, None, None] * dx
                + mk[:, i, 1, None, None] * dy
                + mk[:, i, 2, None, None]
                for i in range(3)
            ]
            return R._canonical_hits(
                ok[:, 0, None, None], ok[:, 1, None, None], ok[:, 2, None, None], *d, kk, hk
            )

        t = jax.lax.map(one, (jnp.swapaxes(m, 0, 1), jnp.swapaxes(o, 0, 1), kind, half))
        return jnp.min(t, axis=0)

    args = (m, o, kind, half, dx, dy)
    run(*args).block_until_ready()
    t = time.perf_counter()
    depth = run(*args).block_until_ready()
    return time.perf_counter() - t, np.asarray(depth)


def main(out_dir: pathlib.Path) -> dict:
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()[0]
    cfg = get_config()
    rig = G.dataset_rig(cfg)
    rows = _people_rows(cfg, rig)
    six = _scenes(cfg, rig, 6, SCENES_PER_POINT, 2)
    for w, h in SIZES:
        c = get_config()
        c.image.width, c.image.height = w, h
        r = scale_rig(rig, w, h)
        t, warm, cpu = _time_render(six, r, c)
        rows.append(
            dict(
                axis="resolution",
                people=6,
                width=w,
                height=h,
                seconds_per_frame=t,
                fps=1.0 / t,
                cpu_seconds_per_frame=cpu,
                warmup_seconds=warm,
            )
        )
    # Whole generator (sampling + render + annotation), 640 x 480.
    times = []
    for i in range(SCENES_PER_POINT + 1):
        t = time.perf_counter()
        G.synth_frame(cfg, rig, i, 1, i)
        times.append(time.perf_counter() - t)
    gen_t = float(np.median(times[1:]))
    # Dense peer at 320 x 240 on a 6-person scene, against the culled cast.
    r320 = scale_rig(rig, 320, 240)
    dense_t, dense_depth = _dense_depth(six[0].scene, r320)
    R.cast(six[0].scene, r320, tile=cfg.render.tile).depth.block_until_ready()
    t = time.perf_counter()
    g = R.cast(six[0].scene, r320, tile=cfg.render.tile)
    g.depth.block_until_ready()
    cast_t = time.perf_counter() - t
    culled = np.asarray(g.depth)
    on_prim = np.asarray(g.prim) >= 0
    dense_on = np.isfinite(dense_depth)
    # Pixels where the two disagree by more than 1 mm (rays tangent to a silhouette can
    # flip between hit and miss with the two evaluation orders of float32 arithmetic).
    differ = (on_prim != dense_on) | (on_prim & dense_on & (np.abs(dense_depth - culled) > 1.0))
    result = dict(
        machine=dict(
            cpus=os.cpu_count(),
            load_average_before=load_before,
            load_average_after=os.getloadavg()[0],
            jax=jax.__version__,
        ),
        target_fps=TARGET_FPS,
        rows=rows,
        generator_seconds_per_frame=gen_t,
        dense_peer=dict(
            width=320,
            height=240,
            people=6,
            dense_seconds=dense_t,
            culled_cast_seconds=cast_t,
            speedup=dense_t / cast_t,
            pixels_differing=int(differ.sum()),
            pixels=int(differ.size),
        ),
    )
    write_json(out_dir / "synthetic.json", result, indent=2)
    _print_table(result, rows, gen_t, load_before)
    return result


def _print_table(result: dict, rows: list[dict], gen_t: float, load_before: float) -> None:
    """The benchmark's table: per row ms and fps, the generator, the dense peer."""
    print(f"synthetic renderer, 3 views (load average {load_before:.1f} on {os.cpu_count()} cores)")
    print(
        f"{'axis':<11}{'people':>7}{'size':>10}{'prims':>7}{'pairs':>8}{'ms/frame':>10}"
        f"{'cpu ms':>8}{'fps':>7}{'fps/target':>11}"
    )
    for r in rows:
        print(
            f"{r['axis']:<11}{r['people']:>7}{r['width']:>5}x{r['height']:<4}"
            f"{r.get('primitives', float('nan')):>7.0f}{r.get('pairs', float('nan')):>8.0f}"
            f"{1e3 * r['seconds_per_frame']:>10.1f}{1e3 * r['cpu_seconds_per_frame']:>8.0f}"
            f"{r['fps']:>7.2f}"
            f"{r['fps'] / TARGET_FPS:>11.2f}"
        )
    print(f"whole generator (sample + render + GT) 640x480: {1e3 * gen_t:.0f} ms/frame")
    d = result["dense_peer"]
    print(
        f"dense peer 320x240, 6 people: dense {1e3 * d['dense_seconds']:.0f} ms vs culled cast "
        f"{1e3 * d['culled_cast_seconds']:.0f} ms (x{d['speedup']:.1f}); pixels differing by "
        f"> 1 mm: {d['pixels_differing']} of {d['pixels']}"
    )


def _people_rows(cfg, rig) -> list[dict]:
    """One row per number of people, 640 x 480: render time, primitives and tile pairs."""
    rows = []
    for n in PEOPLE:
        samples = _scenes(cfg, rig, n, SCENES_PER_POINT, 1)
        t, warm, cpu = _time_render(samples, rig, cfg)
        prims = np.mean([len(s.scene.primitives) for s in samples])
        pairs = np.mean(
            [len(R.build_pairs(s.scene.primitives, rig, cfg.render.tile)) for s in samples]
        )
        rows.append(
            dict(
                axis="people",
                people=n,
                width=640,
                height=480,
                primitives=float(prims),
                pairs=float(pairs),
                seconds_per_frame=t,
                fps=1.0 / t,
                cpu_seconds_per_frame=cpu,
                warmup_seconds=warm,
            )
        )
    return rows


if __name__ == "__main__":
    main(pathlib.Path("outputs/bench"))
