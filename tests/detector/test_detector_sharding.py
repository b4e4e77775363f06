"""Data parallelism: a mesh of 4 forced CPU devices computes the same steps as 1 device.

The device count is fixed when JAX starts, so the run happens in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``.
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
from tolerances import gamma

ROOT = pathlib.Path(__file__).resolve().parents[2]

MULTI_DEVICE = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    sys.path[:0] = [sys.argv[1], sys.argv[1] + "/tests/detector"]
    from test_detector_train import tiny_config, tiny_data
    from mvpose_jax.detector.data import BatchIterator
    from mvpose_jax.detector.state import init_train_state
    from mvpose_jax.detector.train import make_mesh, make_train_step, replicate
    assert jax.device_count() == 4, jax.devices()
    c = tiny_config(batch_size=4)
    c.model.width = 4
    data = tiny_data(8, size=32)
    out = {}
    for n in (4, 1):
        mesh = make_mesh(jax.devices()[:n])
        graphdef, state = init_train_state(c)
        state = replicate(state, mesh)
        step = make_train_step(graphdef, c, mesh)
        it = BatchIterator(data, 4, 3, c.aug, "rgbd")
        losses = []
        for _ in range(2):
            x, kp = it.next()
            state, m = step(state, x, kp, it.state())
            losses.append(float(m["loss"]))
        shard = state["params"]["head"]["kernel"][...].sharding
        out[n] = {"losses": losses, "devices": len(shard.device_set),
                  "head": np.asarray(state["params"]["head"]["kernel"][...]).ravel()[:20].tolist()}
        if n == 4:
            try:
                step(state, x[:2], kp[:2])
            except ValueError as e:
                out["error"] = str(e)
    print("RESULT" + json.dumps(out))
""")


def test_four_devices_same_loss_as_one():
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    proc = subprocess.run(
        [sys.executable, "-c", MULTI_DEVICE, str(ROOT)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1]
    out = json.loads(line[len("RESULT") :])
    assert out["4"]["devices"] == 4 and out["1"]["devices"] == 1
    # The loss is a mean over the batch's B * h * w * J = 4 * 4 * 4 * 10 non-negative terms,
    # summed per device and then across devices, or at once: two float32 orders, each
    # within gamma(n + a few elementwise steps) relative (tests/tolerances.py). The second
    # step's loss adds the first step's parameter differences, which Adam's normalised update
    # keeps at ~lr times that relative error: far below it.
    rtol = 2 * gamma(4 * 4 * 4 * 10 + 16)
    np.testing.assert_allclose(out["4"]["losses"], out["1"]["losses"], rtol=rtol)
    np.testing.assert_allclose(out["4"]["head"], out["1"]["head"], rtol=1e-4, atol=1e-6)
    assert "not a multiple of the 4 devices" in out["error"]
