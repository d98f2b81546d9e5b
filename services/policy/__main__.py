"""`python -m services.policy`: run the local planner service (see services/policy/service.py)."""

import sys

from services.policy.service import main

sys.exit(main())
