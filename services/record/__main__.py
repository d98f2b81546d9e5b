"""``python -m services.record``: the recorder process (``swervenav record``)."""

import sys

from services.record.recorder import main

sys.exit(main())
