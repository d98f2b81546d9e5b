"""swervenav's dashboard (viser, dashboard/app.py) and control API (FastAPI, dashboard/api.py).

Both are one more participant on the Zenoh bus, in one process and one session
(``python -m dashboard``): :mod:`dashboard.state` is the fleet as seen from the bus,
:mod:`dashboard.control` the validated operator commands, :mod:`dashboard.bridge` the
session that feeds the one and publishes the other.
"""
