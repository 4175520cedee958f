"""Physical and control parameters of the CPPPMS.

The defaults are the values of ``docs/spec.md`` section 4: the paper's Table II,
Sections 3.2, 5.1 and 6, completed where the paper is silent (each completed value
is marked *completed* below and listed in ``docs/model.md``).
"""

from __future__ import annotations

import math
import os

from .config import load_toml
from .config import table as get_table
from .errors import ParameterError
from .io import atomic_write_text
from .options import option, options_class

__all__ = ["Params", "muscle_length_range"]

_DEG = math.pi / 180.0


def muscle_length_range(a: float, b: float) -> tuple[float, float]:
    """Open interval of support lengths where the muscle model is valid (m).

    The Chou-Hannaford volume ``V = a S^3 + b S`` (eq. 15) must be positive and the
    muscle must contract when pressurised, ``dV/dS = 3 a S^2 + b < 0`` (eq. 16).
    With ``a < 0 < b`` this gives ``sqrt(-b / (3 a)) < S < sqrt(-b / a)``.

    Parameters
    ----------
    a : float
        Volume coefficient ``a`` of eq. 15 (m^3 / m^3 = dimensionless).
    b : float
        Volume coefficient ``b`` of eq. 15 (m^2).

    Returns
    -------
    (S_min, S_max) : tuple of float
        Bounds of the valid support length (m).
    """
    if not (a < 0.0 < b):
        raise ParameterError(f"muscle coefficients need a < 0 < b, got a = {a}, b = {b} m^2")
    return math.sqrt(-b / (3.0 * a)), math.sqrt(-b / a)


def _vec(n: int, default: tuple[float, ...], unit: str, **bounds):
    """A parameter of ``n`` numbers (no broadcast of a single number)."""
    return option(default, kind="vector", size=n, unit=unit, broadcast=False, **bounds)


@options_class(error=ParameterError, what="parameter")
class Params:
    """Parameters of the CPPPMS, all in SI units.

    Every field has a physical range (in its declaration: at most about a thousand
    times the platform's values, e.g. m_u in (0, 1000] kg, E in (0, 1e13] Pa); a
    value outside it is refused by name, with the range and the unit.

    Construct with keywords (``Params(E=2e9)``), load from TOML
    (:meth:`from_toml`) or a mapping (:meth:`from_mapping`), and override with
    :meth:`replace`: the options mechanism of :mod:`cpppms_ocp.options`
    (:meth:`names`, :meth:`to_dict`). Every field is validated on construction; a
    bad value raises :class:`~cpppms_ocp.errors.ParameterError` (a ``ValueError``)
    naming the field, its value and its valid range.

    Attributes
    ----------
    m_u : float
        Mass of the Up-platform (kg). Table II.
    h2 : float
        Distance from the support tip C to the centre of mass E along the platform
        axis (m). Table II, eq. 32.
    Ra : float
        Radius of the circle of cable exits A_i on the Bottom-platform (m). Eq. 1.
    Rb : float
        Radius of the circle of cable attachments B_i on the Up-platform (m). Eq. 2.
    phi : tuple of 5 float
        Angular positions of the cable exits A_i (rad). Eq. 1:
        (72, -72, 144, -144, 0) deg.
    nu1, nu2 : float
        Design angles of the attachments B_i, ``psi = (nu1, -nu1, nu2, -nu2, 0)``
        (rad). Sec. 3.2 picks nu1 = nu2 = 1.9. Requires ``nu1 <= nu2``.
    E : float
        Effective Young's modulus of the cables (Pa). Table II.
    A_a : float
        Cross-section area of a cable (m^2). Table II.
    mu : float
        Cable damping coefficient (N s/m). Table II, eq. 29.
    R_p : float
        Winch pulley radius (m). *Completed* (0.02 m).
    a : float
        Muscle volume coefficient of eq. 15 (dimensionless). Table II.
    b : float
        Muscle volume coefficient of eq. 15 (m^2). Table II.
    k_s : float
        Stiffness of the support spring (N/m). Table II (10 N/mm).
    h10 : float
        Free length of the support spring (m). *Completed*: 0.466 m balances the
        home pose at mean tensions and mean pressure.
    h1_nominal : float
        Nominal support length (m), eq. 54 and Sec. 3.2 (0.4 m).
    inertia : tuple of 3 float
        Principal moments of inertia of the Up-platform about E in K_E,
        (I_xx, I_yy, I_zz) (kg m^2). *Completed*: uniform disc of mass m_u and
        radius Rb.
    g0 : float
        Gravitational acceleration (m/s^2), acting along -z of K_O. *Completed*.
    f_min, f_max, f_mean : float
        Cable tension bounds and the mean tension the allocation aims at (N).
        *Completed* (10, 200, 105 N). Sec. 5.1 conditions 1-2.
    P_min, P_max, P_mean : float
        Absolute muscle pressure bounds and target (Pa). Sec. 5.1 conditions 3-4.
    P0 : float
        Ambient (atmospheric) absolute pressure (Pa). Eq. 12.
    P_s : float
        Supply absolute pressure of the valve (Pa). *Completed* (6e5 Pa).
    lam : float
        Ratio of specific heats of air (dimensionless). *Completed* (1.4).
    Rg : float
        Specific gas constant of air (J/(kg K)). *Completed* (287).
    Tg : float
        Air temperature in the muscle (K). *Completed* (293.15).
    A_e : float
        Effective orifice area of the fully open valve (m^2). *Completed* (5e-6).
    U_max : float
        Valve command saturation (V). *Completed* (10 V).
    cable_law : {"physical", "paper"}
        Sign convention of the elastic cable law. ``"physical"`` (default): ``R_p theta``
        is the free (unstretched) cable length set by the winch, elongation
        ``delta = S - R_p theta``, tension ``max(E A_a / S * delta + mu dS, 0)`` while
        taut: a stable, dissipative spring, consistent with the stiffness analysis of
        Sec. 3. ``"paper"``: eq. 27-31 and docs/spec.md literally, ``delta = R_p theta - S``,
        ``T = E A_a / S * delta - mu dS``; tension then falls as the cable lengthens
        (negative stiffness) and the damping term injects energy. See docs/model.md.
    slack_eps : float
        Width of the smoothed cable slack switch, in cable elongation (m). Used by
        the ``*_smooth`` model functions only.
    muscle_eps : float
        Width of the smoothed muscle switch, in ``-dV/dS`` (m^2). ``*_smooth`` only.
    flow_eps : float
        Regularisation of the orifice flow near equal pressures (dimensionless, on
        the squared flow function). ``*_smooth`` only; the exact model is
        unregularised.
    smc_p : float
        Fractional power p of the sliding surface, eq. 43 (25/23).
    smc_C1 : tuple of 4 float
        Diagonal of the sliding-surface gain C1, eq. 43 (1.2 each).
    smc_nb : tuple of 3 float
        Uncertainty bound constants (n_b0, n_b1, n_b2) of eq. 42 (150, 1, 1).
    k1, k2 : float
        Pressure P-loop gains of eq. 52 for ``P_r - P <= 0`` and ``P_r - P > 0``
        (V/Pa).
    pd_Kp, pd_Kd : float
        PD gains of eq. 53 (20 each; units of the force level: N m/rad and
        N m s/rad for the angles, N/m and N s/m for h1).
    t_final : float
        Duration of the paper's simulation (s).
    dt_log : float
        The paper's simulation step, used as the logging step (s).
    """

    # Up-platform and geometry
    m_u: float = option(2.0, gt=0.0, le=1e3, unit="kg")
    h2: float = option(0.1, gt=0.0, le=10.0, unit="m")
    Ra: float = option(0.2, gt=0.0, le=10.0, unit="m")
    Rb: float = option(0.2, gt=0.0, le=10.0, unit="m")
    phi: tuple[float, ...] = _vec(5, (72 * _DEG, -72 * _DEG, 144 * _DEG, -144 * _DEG, 0.0), "rad")
    nu1: float = option(1.9, unit="rad")
    nu2: float = option(1.9, unit="rad")
    inertia: tuple[float, ...] = _vec(3, (0.02, 0.02, 0.04), "kg m^2", gt=0.0, le=1e3)
    g0: float = option(9.81, gt=0.0, le=100.0, unit="m/s^2")
    # cables and winches
    E: float = option(1e9, gt=0.0, le=1e13, unit="Pa")
    A_a: float = option(1e-5, gt=0.0, le=1.0, unit="m^2")
    mu: float = option(0.1, ge=0.0, le=1e6, unit="N s/m")
    R_p: float = option(0.02, gt=0.0, le=1.0, unit="m")
    cable_law: str = option("physical", kind="choice", choices=("physical", "paper"))
    f_min: float = option(10.0, ge=0.0, le=1e6, unit="N")
    f_max: float = option(200.0, gt=0.0, le=1e6, unit="N")
    f_mean: float = option(105.0, ge=0.0, le=1e6, unit="N")
    # pneumatic muscle active support
    a: float = option(-0.003, ge=-1e3, le=1e3)
    b: float = option(0.00075, ge=-1e3, le=1e3, unit="m^2")
    k_s: float = option(1e4, gt=0.0, le=1e9, unit="N/m")
    h10: float = option(0.466, gt=0.0, le=10.0, unit="m")
    h1_nominal: float = option(0.4, gt=0.0, le=10.0, unit="m")
    P_min: float = option(1e5, ge=0.0, le=1e8, unit="Pa")
    P_max: float = option(5e5, ge=0.0, le=1e8, unit="Pa")
    P_mean: float = option(3e5, ge=0.0, le=1e8, unit="Pa")
    P0: float = option(1e5, gt=0.0, le=1e7, unit="Pa")
    # air and valve
    P_s: float = option(6e5, gt=0.0, le=1e8, unit="Pa")
    lam: float = option(1.4, gt=1.0, le=3.0)
    Rg: float = option(287.0, gt=0.0, le=1e4, unit="J/(kg K)")
    Tg: float = option(293.15, gt=0.0, le=2000.0, unit="K")
    A_e: float = option(5e-6, gt=0.0, le=1.0, unit="m^2")
    U_max: float = option(10.0, gt=0.0, le=1e3, unit="V")
    # smoothing widths (for *_smooth functions)
    slack_eps: float = option(1e-5, gt=0.0, le=1.0, unit="m")
    muscle_eps: float = option(1e-6, gt=0.0, le=1.0, unit="m^2")
    flow_eps: float = option(1e-4, gt=0.0, le=1.0)
    # controllers from the paper (Table II, Sec. 5.3)
    smc_p: float = option(25.0 / 23.0, gt=1.0, lt=2.0)
    smc_C1: tuple[float, ...] = _vec(4, (1.2, 1.2, 1.2, 1.2), "", gt=0.0, le=1e6)
    smc_nb: tuple[float, ...] = _vec(3, (150.0, 1.0, 1.0), "", ge=0.0, le=1e9)
    k1: float = option(2e-4, gt=0.0, le=1.0, unit="V/Pa")
    k2: float = option(1.5e-4, gt=0.0, le=1.0, unit="V/Pa")
    pd_Kp: float = option(20.0, gt=0.0, le=1e9)
    pd_Kd: float = option(20.0, gt=0.0, le=1e9)
    # simulation (Sec. 6)
    t_final: float = option(10.0, gt=0.0, le=3600.0, unit="s")
    dt_log: float = option(0.01, gt=0.0, le=10.0, unit="s")

    # ------------------------------------------------------------------ checks
    def _check(self) -> None:
        """The cross-field checks (each field's own range is declared on it)."""
        Ixx, Iyy, Izz = self.inertia
        if Ixx + Iyy < Izz or Ixx + Izz < Iyy or Iyy + Izz < Ixx:
            raise ParameterError(
                f"inertia = {self.inertia} kg m^2 violates the triangle inequality of "
                "principal moments (I_i + I_j >= I_k)"
            )
        if not 0.0 <= self.nu1 <= self.nu2 <= math.pi:
            raise ParameterError(
                f"design angles need 0 <= nu1 <= nu2 <= pi rad, got nu1 = {self.nu1}, "
                f"nu2 = {self.nu2} (Sec. 3.2: cables must not cross)"
            )
        if not self.f_min < self.f_mean < self.f_max:
            raise ParameterError(
                f"tension bounds need f_min < f_mean < f_max, got {self.f_min}, "
                f"{self.f_mean}, {self.f_max} N"
            )
        if not 0.0 < self.P_min < self.P_mean < self.P_max:
            raise ParameterError(
                f"pressure bounds need 0 < P_min < P_mean < P_max, got {self.P_min}, "
                f"{self.P_mean}, {self.P_max} Pa"
            )
        if self.P_min < self.P0:
            raise ParameterError(
                f"P_min = {self.P_min} Pa must be >= ambient P0 = {self.P0} Pa "
                "(the valve cannot exhaust below ambient)"
            )
        if self.P_max > self.P_s:
            raise ParameterError(
                f"P_max = {self.P_max} Pa must be <= supply P_s = {self.P_s} Pa "
                "(the valve cannot fill above supply)"
            )
        lo, hi = muscle_length_range(self.a, self.b)
        if not lo < self.h1_nominal < hi:
            raise ParameterError(
                f"h1_nominal = {self.h1_nominal} m must lie in the muscle's valid range "
                f"({lo:.4f}, {hi:.4f}) m"
            )
        if self.dt_log > self.t_final:
            raise ParameterError(
                f"dt_log = {self.dt_log} s must not exceed t_final = {self.t_final} s"
            )

    # ------------------------------------------------------------ properties
    @property
    def psi(self) -> tuple[float, ...]:
        """Angular positions of the attachments B_i in K_C (rad), eq. 2."""
        return (self.nu1, -self.nu1, self.nu2, -self.nu2, 0.0)

    @property
    def h1_range(self) -> tuple[float, float]:
        """Open interval of valid support lengths (m), see :func:`muscle_length_range`."""
        return muscle_length_range(self.a, self.b)

    # ------------------------------------------------------------ I/O
    @classmethod
    def from_toml(cls, path: str | os.PathLike, table: str | None = None) -> Params:
        """Load from a TOML file.

        Parameters
        ----------
        path : path-like
            The TOML file. Keys are field names; missing fields keep their defaults.
        table : str, optional
            Read the fields from this table (e.g. ``"params"``) instead of the top
            level (other tables are left to their readers). A missing table gives
            the defaults.
        """
        data = load_toml(path)
        if table is not None:
            data = get_table(data, table, str(path))
        return cls.from_mapping(data)

    def to_toml(self, path: str | os.PathLike | None = None) -> str:
        """Serialise to TOML text; if ``path`` is given, also write it atomically."""
        lines = ["# cpppms-ocp parameters (SI units; see cpppms_ocp.Params)"]
        for k, v in self.to_dict().items():
            if isinstance(v, str):
                lines.append(f'{k} = "{v}"')
            elif isinstance(v, list):
                lines.append(f"{k} = [{', '.join(repr(float(x)) for x in v)}]")
            else:
                lines.append(f"{k} = {float(v)!r}")
        text = "\n".join(lines) + "\n"
        if path is not None:
            atomic_write_text(path, text)
        return text
