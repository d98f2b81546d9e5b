"""The SAC policy: networks, training, imitation, ablation and its service."""

from pathlib import Path

DEFAULT_POLICY = Path(__file__).with_name("trained")  # the shipped hierarchical policy (no torch needed to name it)
