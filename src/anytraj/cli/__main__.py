"""`python -m anytraj.cli ...`, the same as the `anytraj` command."""

import sys

from anytraj.cli import main

sys.exit(main())
