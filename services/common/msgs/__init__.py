"""Every Zenoh key expression and every wire message of swervenav (see :mod:`.messages`)."""

from services.common.msgs import messages as _messages
from services.common.msgs.messages import *  # noqa: F401,F403

__doc__ = _messages.__doc__
