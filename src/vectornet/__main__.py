"""``python -m vectornet`` (also what ``torchrun -m vectornet`` launches)."""

import sys

from vectornet.cli import main

sys.exit(main())
