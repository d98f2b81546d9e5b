"""swervenav: hierarchical SAC + fuzzy navigation for 4WISD (swerve) robots."""

import os as _os

# One BLAS thread per process unless the user says otherwise. Every service multiplies
# tiny matrices (the actor's 41 x 512 x 512 forward pass, 4-wheel kinematics), where
# OpenBLAS's worker threads only spin: with 10 robots they cost the policy process 16 %
# of a core on this 2-core machine. Set before numpy is first imported (this package's
# __init__ runs before any submodule).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
