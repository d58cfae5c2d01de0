"""Observer configurations the tests build programs from (test support, not a test module).

``config_for`` is ``ObserverConfig.for_robot`` at a given sample period with the settings most
compiler and engine tests were written for — K = 10 1/s (the paper's gain) and the paper's
friction model (Coulomb + viscous, eq. 17) with the model's own rest value — unless a test asks
for others; everything else comes from the robot file, as for every other command.
"""

from jointguard.sim.observer_config import ObserverConfig

OBSERVER_KEYS = ("gain_per_s", "threshold_nm", "contact_threshold_nm", "collision_threshold_nm", "friction_kind",
                 "rest_friction", "integration", "friction_compensation", "word_width", "friction")


def config_for(robot, period_s: float = 1e-3, **options) -> ObserverConfig:
    options.setdefault("gain_per_s", 10.0)
    options.setdefault("friction_kind", "paper")
    options.setdefault("rest_friction", "model")
    return ObserverConfig.for_robot(robot, update_hz=1.0 / period_s, **options)
