import sys

from p2a_jax.cli import main

sys.exit(main())
