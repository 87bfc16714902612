"""cardiopace: heart-rate and VO2 steered rhythmic exercise.

The package is layered as a pure science core (:mod:`cardiopace.science`) inside an
async service shell. The core never imports from the shell.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
