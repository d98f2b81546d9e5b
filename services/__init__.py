"""swervenav: hierarchical SAC + fuzzy navigation for 4WISD (swerve) robots."""

__version__ = "0.1.0"
