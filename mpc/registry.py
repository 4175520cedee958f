"""The one registry of controller kinds: the name a study, a Monte-Carlo task, the
CLI and the C export use for each controller class.

Every class implements :class:`mpc.protocols.Controller` and has ``Options``, its
typed options class.
"""

from __future__ import annotations

from typing import Any

from cpppms_ocp.errors import OptionError
from cpppms_ocp.model import CpppmsModel

from .controllers import PDController, SlidingModeController
from .nmpc import NMPCController

__all__ = ["CONTROLLER_KINDS", "controller_class", "make_controller_of_kind"]

#: controller kind to its class
CONTROLLER_KINDS: dict[str, type] = {
    "smc": SlidingModeController,
    "pd": PDController,
    "nmpc": NMPCController,
}


def controller_class(kind: str) -> type:
    """The class of controller ``kind``.

    Parameters
    ----------
    kind : str
        A key of :data:`CONTROLLER_KINDS`.

    Returns
    -------
    type

    Raises
    ------
    OptionError
        For an unknown kind, listing the valid ones.
    """
    if kind not in CONTROLLER_KINDS:
        raise OptionError(
            f"kind = {kind!r} is not valid; valid kinds: {', '.join(CONTROLLER_KINDS)}"
        )
    return CONTROLLER_KINDS[kind]


def make_controller_of_kind(model: CpppmsModel, kind: str, options: dict[str, Any]):
    """A controller of ``kind`` on ``model`` with ``options`` (its ``Options``).

    Parameters
    ----------
    model : CpppmsModel
        The controller's model.
    kind : str
        A key of :data:`CONTROLLER_KINDS`.
    options : dict
        The controller's options.

    Returns
    -------
    Controller
    """
    return controller_class(kind)(model, **options)
