import sys

from p2a_jax.cli import main

if __name__ == "__main__":  # not in a spawned helper process, which imports this as __mp_main__
    sys.exit(main())
