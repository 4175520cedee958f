"""The parameters an identification can estimate (docs/identification.md).

Model fields of :class:`~cpppms_ocp.Params` (:data:`cpppms_ocp.parametric.SYMBOLIC_FIELDS`)
and groups of the rig's own parameters, each expanding to one parameter per cable or
axis:

- ``stiffness``: cable i's relative stiffness error ``kappa_i`` (-): its tension
  (spring and damper) is ``(1 + kappa_i)`` times the model's;
- ``winch_offset``: winch i's zero offset (rad): the cable's free length is
  ``R_p (theta_i + offset_i)``, ``theta_i`` the encoder's angle;
- ``load_cell_offset``, ``load_cell_gain``: load cell i reads
  ``(1 + gain_i) T_i + offset_i`` (N, -);
- ``imu_rate_bias``: the IMU's constant body-rate bias per axis (rad/s);
- ``dead_zone``: the valve's dead zone (V): a command ``U`` acts as
  ``U - clip(U, -dead_zone, dead_zone)``;
- ``hysteresis``: the half-height ``eta`` (-) of the muscle's Bouc-Wen loop as a
  fraction of its force (the plant's model, :mod:`mpc.plant`): the support's force
  is ``f_p - eta F_m z`` with the loop's state ``z`` a state of the fit;
- ``hysteresis_width``: the loop's width (m), the travel over which ``z``
  saturates (fixed at its nominal 1 mm unless fitted; only with ``hysteresis``).
"""

from __future__ import annotations

from dataclasses import dataclass

from cpppms_ocp import Params
from cpppms_ocp.errors import OptionError
from cpppms_ocp.options import checked_keywords
from cpppms_ocp.parametric import SYMBOLIC_FIELDS

__all__ = ["GROUPS", "IdentParameter", "parameter_names", "parameter_set"]

#: the groups: (members, unit, nominal, scale, default bounds)
GROUPS: dict[str, tuple[tuple[str, ...], str, float, float, tuple[float, float]]] = {
    "stiffness": (tuple("12345"), "-", 0.0, 0.1, (-0.5, 0.5)),
    "winch_offset": (tuple("12345"), "rad", 0.0, 0.01, (-0.2, 0.2)),
    "load_cell_offset": (tuple("12345"), "N", 0.0, 1.0, (-100.0, 100.0)),
    "load_cell_gain": (tuple("12345"), "-", 0.0, 0.01, (-0.5, 0.5)),
    "imu_rate_bias": (tuple("xyz"), "rad/s", 0.0, 0.01, (-0.5, 0.5)),
    "dead_zone": ((), "V", 0.0, 0.1, (0.0, 5.0)),
    "hysteresis": ((), "-", 0.0, 0.01, (0.0, 0.45)),
    "hysteresis_width": ((), "m", 1e-3, 1e-3, (1e-4, 1e-2)),
}


@dataclass(frozen=True)
class IdentParameter:
    """One parameter of an identification.

    Attributes
    ----------
    name : str
        ``E``, ``k_s``, ... or a group member, ``load_cell_offset_3``.
    group : str
        The model field's name, or the group's.
    index : int
        The member's index in its group (cable 0..4, axis 0..2); 0 otherwise.
    unit : str
        Its SI unit.
    nominal : float
        The value the fit starts from (the model's value; 0 for a group member).
    scale : float
        Its typical size (the fit's scaling and the identifiability report's unit).
    lower, upper : float
        Its bounds.

    Notes
    -----
    :attr:`display` is the unit the identifiability report writes combinations in:
    a model field's nominal magnitude (a relative change), 1 for the dimensionless
    groups (``stiffness``, ``load_cell_gain``: their own relative change), the
    scale otherwise.
    """

    name: str
    group: str
    index: int
    unit: str
    nominal: float
    scale: float
    lower: float
    upper: float

    @property
    def display(self) -> float:
        """The unit of this parameter in a reported combination (see Notes)."""
        if self.group in ("stiffness", "load_cell_gain"):
            return 1.0
        return self.scale


def parameter_names() -> list[str]:
    """Every name :func:`parameter_set` accepts: the model fields and the groups."""
    return [*SYMBOLIC_FIELDS, *GROUPS]


@checked_keywords
def parameter_set(names, params: Params, bounds: dict | None = None) -> list[IdentParameter]:
    """The parameters ``names`` (model fields, groups or group members), expanded.

    Parameters
    ----------
    names : sequence of str or str
        E.g. ``["E", "k_s", "load_cell_offset"]`` or ``"E,k_s,load_cell_offset"``;
        ``load_cell_offset_3`` names one member.
    params : Params
        The model's values (the nominal values of the model fields).
    bounds : dict, optional
        Name to ``(lower, upper)``, overriding the defaults (model fields: a factor
        of 2 either side of the nominal value; groups: :data:`GROUPS`).

    Returns
    -------
    list of IdentParameter
    """
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise OptionError(f"no parameters to identify; valid: {', '.join(parameter_names())}")
    out: list[IdentParameter] = []
    for name in names:
        if not isinstance(name, str):
            raise OptionError(f"parameter {name!r} is not a name")
        if name in SYMBOLIC_FIELDS:
            v = float(getattr(params, name))
            lo, hi = sorted((0.5 * v, 2.0 * v)) if v != 0 else (-1.0, 1.0)
            out.append(IdentParameter(name, name, 0, SYMBOLIC_FIELDS[name], v,
                                      abs(v) or 1.0, lo, hi))  # fmt: skip
            continue
        group, _, member = name.rpartition("_")
        if name in GROUPS:
            group, members = name, GROUPS[name][0] or ("",)
        elif group in GROUPS and member in GROUPS[group][0]:
            members = (member,)
        else:
            raise OptionError(
                f"unknown parameter {name!r}; valid: {', '.join(parameter_names())} "
                "(a group's member as e.g. load_cell_offset_3)"
            )
        all_members, unit, nominal, scale, (lo, hi) = GROUPS[group]
        for m in members:
            index = all_members.index(m) if m else 0
            full = f"{group}_{m}" if m else group
            out.append(IdentParameter(full, group, index, unit, nominal, scale, lo, hi))
    if any(p.group == "hysteresis_width" for p in out) and not any(
        p.group == "hysteresis" for p in out
    ):
        raise OptionError("parameter hysteresis_width needs hysteresis in the parameters too")
    seen: set[str] = set()
    for p in out:
        if p.name in seen:
            raise OptionError(f"parameter {p.name!r} is named twice")
        seen.add(p.name)
    if bounds:
        known = {p.name: p for p in out}
        unknown = sorted(set(bounds) - set(known))
        if unknown:
            raise OptionError(f"bounds for {unknown}, not in the parameters {sorted(known)}")
        for i, p in enumerate(out):
            if p.name in bounds:
                lo, hi = (float(b) for b in bounds[p.name])
                if not lo < hi or not lo <= p.nominal <= hi:
                    raise OptionError(
                        f"bounds of {p.name} = ({lo:g}, {hi:g}) {p.unit} must be increasing "
                        f"and hold its nominal value {p.nominal:g}"
                    )
                out[i] = IdentParameter(p.name, p.group, p.index, p.unit, p.nominal, p.scale,
                                        lo, hi)  # fmt: skip
    return out
