"""`python -m services.fuzzy`: run the fuzzy controller service (see services/fuzzy/service.py)."""

import sys

from services.fuzzy.service import main

sys.exit(main())
