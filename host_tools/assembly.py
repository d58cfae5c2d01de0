"""Assembly of the observer program: register allocation and the final :class:`ObserverProgram`.

Owns the step from emitted values and instructions (``host_tools.range_analysis``'s builder, fed
by ``host_tools.emit_observer``) to plain data: parameter addresses (:data:`PARAM_KINDS` order),
the register file's layout (constants deduplicated by code, state, sin/cos pairs, then
temporaries by a linear scan that reuses a register after its value's last read), the
instruction words, the per-instruction :class:`ValueInfo` and the op counts.  It must not change
a format, a value or an instruction's order: what is emitted is what runs.
"""

from __future__ import annotations

from jointguard.hdl.isa import NO_WRITE, Opcode, Space

from .emit_observer import EmittedObserver
from .program import PARAM_KINDS, PARAM_UNITS, Instruction, ObserverProgram, ParamSpec, ValueInfo
from .range_analysis import ProgramBuilder, RangedValue

__all__ = ["assemble"]


def assemble(robot, config, b: ProgramBuilder, emitted: EmittedObserver) -> ObserverProgram:
    """The program of ``robot`` compiled with ``config`` (``sim.observer_config.ObserverConfig``)
    from the builder's values and instructions and what the emission left (``emitted``)."""
    n = robot.n_dof
    params, state, tails = emitted.params, emitted.state, emitted.tails
    # parameters in address order
    param_specs = []
    for i in range(n):
        for kind in PARAM_KINDS:
            v = params[(kind, i)]
            v.loc = (Space.PARAM, len(param_specs))
            init, hi, nominal = v.code
            param_specs.append(ParamSpec(kind, i, len(param_specs), v.fmt, PARAM_UNITS[kind], 0, hi, init,
                                         nominal))
    # registers: constants (dedup by code), state, sin/cos pairs, then temporaries (linear scan)
    init: list[int] = []
    by_code: dict[int, int] = {}
    for v in b.values:
        if v.kind == "const":
            if v.code not in by_code:
                by_code[v.code] = len(init)
                init.append(v.code)
            v.loc = (Space.REG, by_code[v.code])
    for i in range(n):
        for key in ("residual", "momentum_prev"):
            state[key][i].loc = (Space.REG, len(init))
            init.append(0)
    for ins in b.code:
        if ins["op"] == Opcode.SINCOS:
            sin_v, cos_v = ins["dst"]
            sin_v.loc, cos_v.loc = (Space.REG, len(init)), (Space.REG, len(init) + 1)
            init.extend([0, 0])
    base = len(init)
    free: list[int] = []
    top = base
    last_use = {}
    for k, ins in enumerate(b.code):
        for src in (ins["a"], ins["b"]):
            last_use[src.vid] = k
    for k, ins in enumerate(b.code):
        for src in (ins["a"], ins["b"]):
            if src.kind == "temp" and last_use.get(src.vid) == k and src.loc is not None:
                if src.loc[1] not in free:
                    free.append(src.loc[1])
        dst = ins["dst"]
        if isinstance(dst, RangedValue) and dst.kind == "temp" and dst.loc is None:
            if free:
                free.sort(reverse=True)
                dst.loc = (Space.REG, free.pop())
            else:
                dst.loc = (Space.REG, top)
                top += 1
            if dst.vid not in last_use:            # never read: free at once
                free.append(dst.loc[1])
    init.extend([0] * (top - base))

    instructions, infos, sincos_values = [], [], {}
    counts: dict[str, int] = {}
    for ins in b.code:
        op = ins["op"]
        counts[Opcode(op).mnemonic] = counts.get(Opcode(op).mnemonic, 0) + 1
        dst = ins["dst"]
        if op == Opcode.SINCOS:
            address = dst[0].loc[1]
            sincos_values[address] = tuple(_value_info(v) for v in dst)
            info = _value_info(dst[0])
        elif op in NO_WRITE:
            address, info = 0, None
        else:
            address, info = dst.loc[1], _value_info(dst)
        instructions.append(Instruction(op, address, ins["a"].loc, ins["b"].loc, ins["la"], ins["lb"], ins["shift"],
                                        ins["gate"], ins["export"], ins["flag"], ins["note"]))
        infos.append(info)
    order = sorted(tails)
    limits = emitted.limits
    return ObserverProgram(
        robot_name=robot.name, n_dof=n, sample_period_s=limits.period_s, integration=config.integration,
        friction_compensation=config.friction_compensation, word_width=b.W, alu_width=b.XW,
        instructions=tuple(instructions), register_init=tuple(init), params=tuple(param_specs),
        inputs=tuple(emitted.inputs),
        state_registers={k: [v.loc[1] for v in vals] for k, vals in state.items()},
        residual_format=emitted.residual_format, detection_format=emitted.detection_format, values=tuple(infos),
        sincos_values=sincos_values, cordic=emitted.cordic,
        error_bound_nm=tuple(tails[i]["error"] for i in order),
        residual_error_bound_nm=tuple(tails[i]["residual_error"] for i in order),
        momentum_error_bound_nms=tuple(tails[i]["momentum_error"] for i in order),
        bias_error_bound_nm=tuple(tails[i]["bias_error"] for i in order),
        torque_clamp_nm=tuple(limits.torque_clamp_nm), velocity_range_rad_s=tuple(limits.velocity_range_rad_s),
        current_range_a=tuple(limits.current_range_a),
        polynomial_degree=emitted.polynomial_degree, op_counts=counts,
        _counts_per_rev=tuple(j.counts_per_joint_rev for j in robot.joints),
        friction_kind=config.friction_kind, rest_friction=config.rest_friction, stribeck=emitted.stribeck,
        stribeck_velocity_min_rad_s=tuple(limits.stribeck_velocity_min_rad_s),
        gravity_format=emitted.gravity_format, gravity_error_bound_nm=emitted.gravity_error_bound_nm,
        config=config, sigmoid=emitted.sigmoid,
        threshold_error_bound_nm=tuple(tails[i]["threshold_error"] for i in order))


def _value_info(v: RangedValue) -> ValueInfo:
    return ValueInfo(v.name, v.fmt, v.low, v.high, v.mag, v.error, v.unit)
