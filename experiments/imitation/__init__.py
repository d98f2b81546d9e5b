"""The imitation line: DWA clones into the SAC actor, their diagnostics, the implicit clone.

Importing it registers its drivers into the evaluation (``EvalConfig.driver``, ``eval
--driver`` of ``python -m experiments.imitation``): the split drivers of
:mod:`~experiments.imitation.diagnose` and ``variant`` (:mod:`~experiments.imitation.variants`).
"""

from experiments.imitation import diagnose, variants  # noqa: F401  (they register their drivers)
