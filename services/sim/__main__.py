"""`python -m services.sim`: run the simulator service (see services/sim/service.py)."""

import sys

from services.sim.service import main

sys.exit(main())
