"""`python -m hybrid_vio ...` (and `torchrun -m hybrid_vio train ...`) is the same as the `hybrid-vio` command."""
import sys

from hybrid_vio.cli import main

if __name__ == "__main__":
    sys.exit(main())
