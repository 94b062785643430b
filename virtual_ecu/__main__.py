"""`python -m virtual_ecu` = the `virtual-ecu` command."""

import sys

from virtual_ecu.cli import main

sys.exit(main())
