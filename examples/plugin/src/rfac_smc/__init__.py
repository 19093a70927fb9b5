"""rfac-gym-smc: an example plugin for rfac-gym, one controller class.

``SlidingMode`` (name ``smc``) is a boundary-layer sliding-mode controller around a nominal model (Slotine & Li,
Applied Nonlinear Control, ch. 7). The package declares it in the entry-point group ``rfac_gym.controllers``
(``smc = "rfac_smc:SlidingMode"``, see ``pyproject.toml``), so once installed ``policies.make("smc", env,
model=...)`` and every ``rfac-bench`` command know it; without installing, ``rfac_smc:SlidingMode`` names it wherever a
policy spec is accepted (with ``src/`` on ``PYTHONPATH``).
"""

from .sliding_mode import SlidingMode

__all__ = ["SlidingMode"]
__version__ = "0.1.0"
