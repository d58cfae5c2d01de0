"""The per-robot register map: the FPGA's registers filled in from the robot's compiled design.

Owns :func:`register_map_for`: the plain per-robot data of ``protocol.registers.build_register_map``
(writable ranges, reset values, the observer parameters' and the telemetry's ``frac_bits``)
computed from the compiled observer program, the controller's constants (``ControlConfig``)
and the front end's settings.  It must not define a register (``protocol.registers`` does) nor
a format (``hdl.qformat``, the compiler, ``hdl.joint_control``).
"""

from __future__ import annotations

from jointguard.hdl.frontend import SensorFrontEnd
from jointguard.hdl.joint_control import LIMIT_REGISTERS, ControlConfig
from jointguard.hdl.top import telemetry_shift
from jointguard.protocol.registers import DEVICE_ID, RegisterMap, build_register_map

from .compiler import PARAM_KINDS, ObserverProgram

__all__ = ["register_map_for", "program_hash32"]


def program_hash32(program: ObserverProgram) -> int:
    """The ``program_hash`` register: the first 32 bits of ``program.sha256``."""
    return int(program.sha256[:8], 16)


def register_map_for(robot, program: ObserverProgram, control: ControlConfig, frontend: SensorFrontEnd) -> RegisterMap:
    """The register map of ``robot``'s FPGA (``hdl.top.JointGuardTop`` of the same three)."""
    n = program.n_dof
    if robot.n_dof != n or control.n != n or frontend.n_joints != n:
        raise ValueError(f"joints: robot {robot.n_dof}, program {n}, control {control.n}, front end "
                         f"{frontend.n_joints}; expected all equal")
    shift = telemetry_shift(program.word_width)
    per_robot = {
        "adc_offset": {"reset": list(frontend.offsets_init)},
        "adc_gain": {"reset": list(frontend.gains_init)},
        "filter_length": {"max": frontend.max_filter_length, "reset": list(frontend.filter_length_init)},
        "index_mode": {"reset": [mode.value for mode in frontend.index_mode_init]},
        "stuck_limit": {"reset": frontend.stuck_limit_init},
        "residual": {"frac_bits": program.residual_format.frac_bits - shift},
        "gravity": {"frac_bits": program.gravity_format.frac_bits - shift},
        "program_hash": {"reset": program_hash32(program)},
        "n_joints": {"reset": n},
        "device_id": {"reset": DEVICE_ID},
    }
    for kind in PARAM_KINDS:
        specs = [program.param(kind, j) for j in range(n)]
        per_robot[kind] = {"frac_bits": [p.fmt.frac_bits for p in specs], "unit": specs[0].unit,
                           "min": [p.min_code for p in specs], "max": [p.max_code for p in specs],
                           "reset": [p.init_code for p in specs]}
    for name in ("kp", "kd", "kr", *LIMIT_REGISTERS):
        low, high = control.register_range(name)
        per_robot[name] = {"min": low, "max": high, "reset": [control.register_init(name, j) for j in range(n)]}
    for name in ("contact_reaction", "collision_reaction", "fault_reaction"):
        per_robot[name] = {"reset": control.register_init(name)}
    return build_register_map(n, per_robot)
