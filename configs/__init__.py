"""Experiment configs: every ``configs/<name>.py`` defines ``get_config(arg=None)``.

Values several configs share live here.
"""

#: the paper's label schedule of the refinement, (k, step mm): {(3, 50), (5, 10), (7, 2),
#: (7, 1)} in cm (the library's default, ``mvpose_jax.multiview.refine.PAPER_SCHEDULE``).
PAPER_SCHEDULE = ((3, 500.0), (5, 100.0), (7, 20.0), (7, 10.0))
#: the two-stage schedule of the smoke variants.
SMOKE_SCHEDULE = ((3, 500.0), (3, 100.0))
