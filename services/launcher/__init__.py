"""`swervenav up` / `down` / `compose`: the whole stack from stack.yaml (see :mod:`.up`)."""

from services.launcher.up import *  # noqa: F401,F403
from services.launcher.up import _alive  # noqa: F401
