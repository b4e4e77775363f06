"""``python -m mvpose_jax.evaluate``: the evaluation command line."""

import sys

from mvpose_jax.evaluate.cli import main

if __name__ == "__main__":
    sys.exit(main())
