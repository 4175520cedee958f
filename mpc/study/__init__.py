"""The comparison study (paper Sections 5-6, Table III, Figs. 11-18).

:func:`run_compare` runs each configured controller on the eq. 54 circle on the
flexible plant with model uncertainty, and writes the Table III rows (CSV and
Markdown), the figures and every run (NPZ + JSON). :func:`run_rates` repeats the
comparison over control steps, holds and PD gain levels (docs/spec.md section 6).

- :mod:`.specs`: typed controller specs (:class:`ControllerSpec`), the settings
  (:class:`StudySettings`) and the TOML configuration (:class:`StudyConfig`);
- :mod:`.metrics`: a run's metrics and the tables (:class:`StudyResult`);
- :mod:`.run`: running and writing the studies.

Configuration: a TOML file with optional tables

    [params]       overrides of cpppms_ocp.Params (the plant and the controllers)
    [study]        t_final, dt_control, dt_log, hold, uncertainty, seed, reference,
                   sensors, t_settle (:class:`StudySettings`)
    [sensors]      the rig's sensors (:class:`mpc.estimation.RigSensorOptions`,
                   without ``seed``: the noise is seeded with the run's seed)
    [controllers.NAME]  kind = "smc" | "pd" | "nmpc", that controller's options, and
                   estimator = "ekf" | "mhe" | "none" (what the controller reads)

Without ``[controllers]`` the defaults are the paper's SMC and PD plus, because the
paper's gains diverge or track poorly on this plant (docs/study.md), a tuned SMC and
a tuned PD.
"""

from .metrics import ESTIMATION_ROWS, METRIC_ROWS, StudyResult, metrics, slug, write_study
from .run import RATE_CASES, run_compare, run_rates, simulate_settings
from .specs import (
    DEFAULT_CONTROLLERS,
    ESTIMATOR_SETTLE,
    ESTIMATORS,
    OFFSET_FREE_NMPC,
    RIG_ESTIMATOR,
    RIG_SENSORS,
    RIG_WINCH,
    ControllerSpec,
    StudyConfig,
    StudySettings,
    check_specs,
    make_controller,
    resolve_spec,
)

__all__ = [
    "DEFAULT_CONTROLLERS",
    "ESTIMATION_ROWS",
    "ESTIMATORS",
    "ESTIMATOR_SETTLE",
    "METRIC_ROWS",
    "OFFSET_FREE_NMPC",
    "RATE_CASES",
    "RIG_ESTIMATOR",
    "RIG_SENSORS",
    "RIG_WINCH",
    "ControllerSpec",
    "StudyConfig",
    "StudyResult",
    "StudySettings",
    "check_specs",
    "make_controller",
    "metrics",
    "resolve_spec",
    "run_compare",
    "run_rates",
    "simulate_settings",
    "slug",
    "write_study",
]
