"""`python -m services.planner`: run the global planner service (see services/planner/service.py)."""

import sys

from services.planner.service import main

sys.exit(main())
