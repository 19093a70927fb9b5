"""The paper's controllers and their peers as Stable-Baselines3-compatible deterministic policies.

``policies.make(name, env, **kwargs)`` builds one by name; ``policies.names()`` lists the names (the built-ins below,
laws given to ``policies.register(cls)`` and installed plugins of the entry-point group ``rfac_gym.controllers``), and
``module:Class`` names any importable controller class (:mod:`policies.registry`).
``policies.check_controller(cls)`` checks a class against the contract every law meets (:mod:`policies.checks`). Every controller
has SB3's ``predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)`` and
works with ``stable_baselines3.common.evaluation.evaluate_policy``, DummyVecEnv and SubprocVecEnv.

==========  ==============================================================  ==========================================
name        law                                                             class
==========  ==============================================================  ==========================================
pd          PD on the joint error                                           :class:`policies.classic.PD`
ctc         computed torque with a nominal model (eqs. 3-6)                 :class:`policies.classic.CTC`
regressor   regressor-based adaptive (eqs. 8-13)                            :class:`policies.lyapunov.RegressorAdaptive`
slotine-li  Slotine-Li adaptive (eqs. 14-16)                                :class:`policies.lyapunov.SlotineLi`
fat         function approximation (eq. 17; eq. 18 as variant="kai")        :class:`policies.lyapunov.FAT`
rfac        regressor-free adaptive (eqs. 19-23), the paper's proposal      :class:`policies.rfac.RFAC`
tdc         time-delay control (Youcef-Toumi & Ito 1990)                    :class:`policies.peers.TDC`
adrc        linear ADRC with an extended state observer (Gao 2003)          :class:`policies.peers.ADRC`
==========  ==============================================================  ==========================================
"""

from __future__ import annotations

from typing import Any

from . import registry
from .base import Controller, NominalModel, PerEnv, per_env_size, resolve_model
from .classic import CTC, PD
from .lyapunov import FAT, RegressorAdaptive, SlotineLi
from .peers import ADRC, TDC
from .registry import ENTRY_POINT_GROUP, get_class, register, unregister
from .rfac import RFAC

__all__ = [
    "make",
    "names",
    "NAMES",
    "CONTROLLERS",
    "register",
    "unregister",
    "get_class",
    "check_controller",
    "ENTRY_POINT_GROUP",
    "Controller",
    "NominalModel",
    "resolve_model",
    "PerEnv",
    "PD",
    "CTC",
    "RegressorAdaptive",
    "SlotineLi",
    "FAT",
    "RFAC",
    "TDC",
    "ADRC",
]

for _cls in (PD, CTC, RegressorAdaptive, SlotineLi, FAT, RFAC, TDC, ADRC):
    registry._builtin(_cls)


def _check_declarations(cls: type) -> list[str]:
    from .checks import check_declarations

    return check_declarations(cls)


registry.validator = _check_declarations

#: name -> class: a live view of the registry (built-ins, :func:`register`, installed plugins).
CONTROLLERS: registry.ControllerMapping = registry.ControllerMapping()


def names() -> tuple[str, ...]:
    """Every controller name: the built-ins, laws given to :func:`register`, installed plugins."""
    return registry.names()


def __getattr__(attr: str) -> Any:
    if attr == "NAMES":  # kept live: a law registered later is listed too
        return registry.names()
    if attr == "check_controller":
        from .checks import check_controller

        return check_controller
    raise AttributeError(f"module 'policies' has no attribute {attr!r}")


def make(name: str, env: Any, **kwargs: Any) -> Controller:
    """Build the controller ``name`` for ``env`` (a gymnasium Env or an SB3 VecEnv).

    Args:
        name: a name of :func:`names` (built-in, registered or an installed plugin) or ``module:Class``.
        env: the environment the controller will drive (only dt, tau_max, observation_layout, period are read,
            and the true model for ``model="true"``).
        **kwargs: the controller's gains and options (see its class); unknown keywords raise ``TypeError``. A
            keyword of the class's ``per_env_keywords`` may be a :class:`PerEnv` value, one per env.

    Raises:
        ValueError: unknown name (the message lists the valid ones) or a bad gain value.
        TypeError: ``name`` is not a string or an unknown keyword.
    """
    if not isinstance(name, str):
        raise TypeError(f"controller name must be a string, one of {list(names())}; got {name!r}")
    cls = get_class(name)
    per_env_size(cls.name, cls.per_env_keywords, kwargs, None)  # a PerEnv value for a structural keyword: named error
    try:
        return cls(env, **kwargs)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            import inspect

            valid = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "env")]
            raise TypeError(f"{cls.name}: {exc}; valid keywords: {valid}") from None
        raise
