"""Adaptive ECMS (A-ECMS): the ECMS minimisation with a PI law on the SOC error.

Per step the split minimises the ECMS Hamiltonian of ``hevmpc.policies.ecms`` (fuel plus s times
the battery's chemical energy change over the fuel's heating value, on a grid of feasible
splits) with the equivalence factor

    s(k) = clamp(s0 + kp e(k) + ki I(k), s_min, s_max),   e = SOC_ref - SOC,
    I(k) = sum over j < k of e(j) dt,

where the integral I is zeroed by ``reset`` and holds (conditional-integration anti-windup) while
s sits at a clamp and e would push it further past it. A battery below SOC_ref makes electricity
dearer (larger s) and the strategy spends less of it; the integral removes the steady SOC offset
that the proportional term alone leaves over a long drive. The law is causal: it reads only this
step's SOC and demand, never the preview. s0, kp and ki were tuned once on the trained route
drives (``tools/tune_aecms.py``), never on the drive being evaluated.

In full-hybrid operation the minimisation is ECMS's full one (engine off or on, u > 1, the start
cost, the stop hysteresis, the braking idle, the minimum on-time; ``hevmpc.policies.ecms``: each
reads this step's observation and the strategy's own past steps only) and the law's numbers and
shares are ``[aecms.full]``, tuned for it on the same trained drives (``tools/tune_aecms.py
--vehicle full``).
"""

from __future__ import annotations

from hevmpc.policies.base import Decision, Observation
from hevmpc.policies.ecms import EcmsPolicy
from hevmpc.policies.settings import AecmsSettings, EcmsFullSettings, EcmsSettings, default_settings
from hevmpc.vehicle.vehicle import Vehicle


class AecmsPolicy(EcmsPolicy):
    """ECMS whose equivalence factor follows a clamped PI law on SOC_ref - SOC."""

    name = "aecms"

    def __init__(self, vehicle: Vehicle, settings: AecmsSettings | None = None) -> None:
        self.aecms_settings = settings or default_settings().aecms
        a = self.aecms_settings
        ecms = EcmsSettings(
            equivalence_factor=a.equivalence_factor,
            soc_feedback_gain=a.soc_feedback_gain,
            reference_cycle=", ".join(a.tuning_drives),
            split_grid_points=a.split_grid_points,
            model=a.model,
            full=EcmsFullSettings(
                equivalence_factor=a.full.equivalence_factor,
                soc_feedback_gain=a.full.soc_feedback_gain,
                reference_cycle=", ".join(a.full.tuning_drives),
                engine_torque_points=a.full.engine_torque_points,
                start_fuel_share=a.full.start_fuel_share,
                stop_restart_share=a.full.stop_restart_share,
                braking_idle_share=a.full.braking_idle_share,
            ),
        )
        super().__init__(vehicle, ecms)
        self._law = a.full if self.full else a
        self._integral_soc_s = 0.0

    def reset(self) -> None:
        """Zero the integral of the SOC error for a new drive."""
        super().reset()
        self._integral_soc_s = 0.0

    @property
    def integral_soc_s(self) -> float:
        """I: the integrated SOC error so far in this drive (SOC x s)."""
        return self._integral_soc_s

    def _unclamped_factor(self, soc: float) -> float:
        a = self._law
        return (
            a.equivalence_factor
            + a.soc_feedback_gain * (self._soc_ref - soc)
            + a.soc_integral_gain_per_s * (self._integral_soc_s)
        )

    def equivalence_factor(self, soc: float) -> float:
        """s(k) of the PI law at this SOC and the integral so far, clamped to [s_min, s_max]."""
        a = self._law
        return min(max(self._unclamped_factor(soc), a.equivalence_factor_min), a.equivalence_factor_max)

    def decide(self, obs: Observation) -> Decision:
        """The ECMS split with this step's s; then the SOC error is integrated, unless that winds up s."""
        decision = super().decide(obs)
        a = self._law
        error = self._soc_ref - obs.soc
        s = self._unclamped_factor(obs.soc)
        winding_up = (s >= a.equivalence_factor_max and error > 0) or (
            s <= a.equivalence_factor_min and error < 0
        )
        if not winding_up:
            self._integral_soc_s += error * self._dt
        return decision

    def describe(self) -> dict[str, object]:
        """The strategy's name and its A-ECMS settings."""
        return {"name": self.name, **self.aecms_settings.model_dump()}
