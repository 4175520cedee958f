"""The EKF in the exported C packages: its functions and the C text of its API,
shared by the SMC/PD packages (:mod:`mpc.export`) and the NMPC's
(:mod:`mpc.nmpc.export`).

The API (static memory, no malloc): ``<prefix>_ekf_reset(x0)`` and
``<prefix>_ekf_update(theta, dtheta, U, y, x_hat, d)`` over the generated
``<prefix>_ekf_step`` and ``<prefix>_ekf_disturbance``
(:class:`~mpc.estimators.ExtendedKalmanFilter`); ``ekf_main.c`` is the harness
``ekf_harness in.csv out.csv``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from cpppms_ocp.codegen import harness_c
from cpppms_ocp.model import CpppmsModel

from .estimators import NX_AUG, ExtendedKalmanFilter

__all__ = [
    "ekf_bench",
    "ekf_declarations",
    "ekf_definitions",
    "ekf_functions",
    "ekf_harness",
    "ekf_state",
]


def ekf_functions(ekf: ExtendedKalmanFilter) -> dict[str, ca.Function]:
    """The package functions of the EKF: its step and its disturbance.

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        The filter to generate (built with ``compile=False``: its graph is generated).

    Returns
    -------
    dict
        ``{"ekf_step": ..., "ekf_disturbance": ...}`` for
        :class:`cpppms_ocp.codegen.CPackage`.
    """
    return {"ekf_step": ekf.step_function, "ekf_disturbance": ekf.disturbance_function}


def ekf_declarations(name: str, dt: float) -> str:
    """The header's EKF API: ``<name>_ekf_reset`` and ``<name>_ekf_update``.

    Parameters
    ----------
    name : str
        Package prefix.
    dt : float
        The filter's step (s), stated in the comment.

    Returns
    -------
    str
        C declarations with their documentation.
    """
    return f"""/* The EKF (mpc.estimators.ExtendedKalmanFilter, the rig's sensors, step {dt!r} s):
 * the state, the disturbance, the IMU's rate bias and the cables' stiffness error
 * from raw measurements.
 *   reset: start from the state x0[9], zero disturbances, the default covariance.
 *   update: predict over one step with the winch ramp theta[5] (rad) + dtheta[5]
 *     (rad/s) t and the valve voltage U (V) applied since the last update, correct
 *     with y[13] = [load-cell tensions (5, N), support length (m), pressure (Pa),
 *     IMU orientation (3, rad), IMU body rates (3, rad/s)] sampled at the step's
 *     end; outputs the estimated state x_hat[9] and the disturbance d[5] (N m, N m,
 *     N m, N; N), either may be NULL. Returns 0, -1 on an evaluation error, 3 if the
 *     estimate is not finite (the filter keeps its last finite estimate). */
int {name}_ekf_reset(const double x0[9]);
int {name}_ekf_update(const double theta[5], const double dtheta[5], double U,
                      const double y[13], double x_hat[9], double d[5]);"""


def ekf_state(ekf: ExtendedKalmanFilter, dt: float, tau: float) -> str:
    """The EKF's static state in the API source (after the includes), and that of
    the low-pass its disturbance goes through before a controller reads it
    (``lowpass_`` of :func:`ekf_definitions`; the Python controllers'
    :class:`~mpc.controllers.DisturbanceFilter`).

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        The filter (its initial covariance).
    dt : float
        Its step (s): the winch angles at the step's end for the disturbance, and
        the low-pass's interval.
    tau : float
        The low-pass's time constant (s), >= 0 (0 passes the estimate through).

    Returns
    -------
    str
        C definitions (the state, the covariance, ``dt_``, the low-pass's state).
    """
    sigma2 = ", ".join(repr(float(v) ** 2) for v in ekf.initial_sigma())
    alpha = 1.0 if tau == 0.0 else float(-np.expm1(-dt / tau))
    return f"""/* the EKF: augmented state, covariance (column-major), its next values */
#define NXI_ {NX_AUG}
static double xi_[NXI_], cov_[NXI_ * NXI_], xi_next_[NXI_], cov_next_[NXI_ * NXI_];
static const double sigma2_[NXI_] = {{{sigma2}}};
static const double dt_ = {dt!r};
/* the disturbance low-pass (first order, tau {tau!r} s): its gain per step, state */
static const double alpha_ = {alpha!r};
static double d_filt_[5];
static int d_fresh_ = 1;
"""


def ekf_definitions(name: str) -> str:
    """The EKF's API functions (after :func:`ekf_state` and the package buffers).

    Parameters
    ----------
    name : str
        Package prefix.

    Returns
    -------
    str
        C definitions of ``<name>_ekf_reset``, ``<name>_ekf_update`` and the
        static ``lowpass_(d)``: one step of the disturbance low-pass on ``d[5]``
        (NULL: zero) into ``d_filt_``, the first after a reset passing ``d``.
    """
    return f"""/* one step of the disturbance low-pass into d_filt_ (d NULL: zero); the first
 * after a reset passes d through */
static void lowpass_(const double d[5]) {{
  for (int i = 0; i < 5; ++i) {{
    double v = d ? d[i] : 0.0;
    d_filt_[i] = d_fresh_ ? v : d_filt_[i] + alpha_ * (v - d_filt_[i]);
  }}
  d_fresh_ = 0;
}}

int {name}_ekf_reset(const double x0[9]) {{
  memset(xi_, 0, sizeof xi_);
  memset(cov_, 0, sizeof cov_);
  for (int i = 0; i < 9; ++i) xi_[i] = x0[i];
  for (int i = 0; i < NXI_; ++i) cov_[i * (NXI_ + 1)] = sigma2_[i];
  d_fresh_ = 1;
  return 0;
}}

int {name}_ekf_update(const double theta[5], const double dtheta[5], double U,
                      const double y[13], double x_hat[9], double d[5]) {{
  arg_ekf_step[0] = xi_; arg_ekf_step[1] = cov_; arg_ekf_step[2] = theta;
  arg_ekf_step[3] = dtheta; arg_ekf_step[4] = &U; arg_ekf_step[5] = y;
  res_ekf_step[0] = xi_next_; res_ekf_step[1] = cov_next_;
  if ({name}_ekf_step(arg_ekf_step, res_ekf_step, iw_ekf_step, w_ekf_step, 0)) return -1;
  for (int i = 0; i < NXI_; ++i) if (!isfinite(xi_next_[i])) return 3;
  for (int i = 0; i < NXI_ * NXI_; ++i) if (!isfinite(cov_next_[i])) return 3;
  memcpy(xi_, xi_next_, sizeof xi_);
  memcpy(cov_, cov_next_, sizeof cov_);
  if (x_hat) for (int i = 0; i < 9; ++i) x_hat[i] = xi_[i];
  if (d) {{
    double theta_end[5];
    for (int i = 0; i < 5; ++i) theta_end[i] = theta[i] + dt_ * dtheta[i];
    arg_ekf_disturbance[0] = xi_; arg_ekf_disturbance[1] = theta_end;
    res_ekf_disturbance[0] = d;
    if ({name}_ekf_disturbance(arg_ekf_disturbance, res_ekf_disturbance, iw_ekf_disturbance,
                               w_ekf_disturbance, 0)) return -1;
  }}
  return 0;
}}

"""


def ekf_harness(name: str) -> str:
    """``ekf_main.c``: the EKF on recorded commands and measurements.

    Parameters
    ----------
    name : str
        Package prefix.

    Returns
    -------
    str
        The harness's C source.
    """
    body = f"""    double x_hat[9], d[5];
    if (v[0] > 0.5) {name}_ekf_reset(v + 1);
    int code = {name}_ekf_update(v + 10, v + 15, v[20], v + 21, x_hat, d);
    if (code) {{ fprintf(stderr, "row %ld: estimator status %d\\n", rows + 1, code); return 1; }}
    for (int i = 0; i < 9; ++i) fprintf(out, i ? ",%.17g" : "%.17g", x_hat[i]);
    for (int i = 0; i < 5; ++i) fprintf(out, ",%.17g", d[i]);
    fprintf(out, "\\n");"""
    title = (
        " * ekf_harness: the EKF on recorded commands and measurements.\n"
        " * in.csv:  header line, then rows reset (1: reset to x0 first), x0[9], theta[5],\n"
        " *          dtheta[5], U, y[13]                                           (34 columns)\n"
        " * out.csv: x_hat[9], d[5]                                                 (14 columns)"
    )
    header = ",".join([f"x{i}" for i in range(9)] + [f"d{i}" for i in range(5)])
    return harness_c(name, title, "34", header, body).replace("main.c: CSV", "ekf_main.c: CSV")


def bench_measurement(model: CpppmsModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The benches' EKF input: a tracking state, the winch angles of taut cables and
    their exact measurement (13).

    Parameters
    ----------
    model : CpppmsModel
        The package's model.

    Returns
    -------
    x : ndarray (9,)
    theta : ndarray (5,)
    y : ndarray (13,)
    """
    from .sensors import Sensors

    x = np.array([0.001, 0.211, -0.109, 0.4005, 0.001, 0.051, 0.011, 0.0, 3.0e5])
    S = np.array(model.cable_lengths(x[:4]).full()).ravel()
    theta = (S - 4e-3) / model.params.R_p  # taut cables
    m = Sensors(model).exact(0.0, x, theta)
    y = np.r_[m.tensions, m.h1, m.pressure, m.orientation, m.body_rates]
    return x, theta, y


def ekf_bench(name: str, model: CpppmsModel, calls: str) -> str:
    """C statements for a bench's ``main``: time ``<name>_ekf_update`` on the exact
    measurement of a taut state, the winches still (:func:`bench_measurement`).

    They define ``t_ekf`` (s per update) and ``ekf_status`` (the first update's),
    call the bench's ``now()`` and add to its ``double sink``.

    Parameters
    ----------
    name : str
        Package prefix.
    model : CpppmsModel
        The package's model.
    calls : str
        C expression of the number of timed updates.

    Returns
    -------
    str
    """
    x, theta, y = bench_measurement(model)

    def arr(v):
        return ", ".join(repr(float(a)) for a in v)

    return f"""  /* the EKF on the exact measurement of a taut state, the winches still */
  const double ekf_x0[9] = {{{arr(x)}}};
  const double ekf_theta[5] = {{{arr(theta)}}}, ekf_dtheta[5] = {{0}};
  const double ekf_y[13] = {{{arr(y)}}};
  double ekf_x_hat[9], ekf_d[5];
  long n_ekf = {calls};
  {name}_ekf_reset(ekf_x0);
  int ekf_status = {name}_ekf_update(ekf_theta, ekf_dtheta, 0.0, ekf_y, ekf_x_hat, ekf_d);
  double t0_ekf = now();
  for (long i = 0; i < n_ekf; ++i) {{
    {name}_ekf_update(ekf_theta, ekf_dtheta, 0.0, ekf_y, ekf_x_hat, ekf_d);
    sink += ekf_x_hat[0];
  }}
  double t_ekf = (now() - t0_ekf) / n_ekf;
"""
