"""From a profile and a controller name to the controller the session runs.

:func:`make_controller` is the registry's :func:`~mrm_hil.control.registry.build` (the names, their
laws and factories are in mrm_hil/control/registry.py, the one table). The runtime sees one
small interface (:class:`mrm_hil.control.registry.Controller`): reset(ControlInput),
update(ControlInput) -> an output with .torque_nm (motor side), log_fields() (the /cycle fields
it adds) and log_values(output) (their values, in that order). Every built-in controller logs the
same estimate fields first, so that inspect and experiment compare them by name: q_hat_rad (the
reference it tracks), tau_f_hat_nm, f_ext_hat_n, z_hd_hat_m (NaN where a controller has no such
estimate).

Also here, for the session and older callers: the safety layer's HoldController, the nominal
model, and run's pd law (mrm_hil/control/pd.py).
"""

from __future__ import annotations

from mrm_hil.config import Profile
from mrm_hil.control.hold import HoldController
from mrm_hil.control.pd import PD_GAIN_DEFAULTS, JointPdController, PdOutput
from mrm_hil.control.pd import pd_gains as _pd_gains
from mrm_hil.control.registry import build as make_controller
from mrm_hil.model.nominal import nominal_drive, nominal_geometry

__all__ = ["make_controller", "HoldController", "nominal_geometry", "nominal_drive", "JointPdController", "PdOutput",
           "PD_GAIN_DEFAULTS", "pd_gains"]


def pd_gains(profile: Profile) -> dict[str, float]:
    """run's pd gains: its [controllers.pd] table over PD_GAIN_DEFAULTS (unknown keys refused)."""
    return _pd_gains(profile, "pd")
