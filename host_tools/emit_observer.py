"""Emission of the observer update: the dynamics DAG and the per-joint observer, as instructions.

Owns :class:`ObserverEmitter`, which walks the traced dynamics (``sim.dynamics``: p, β and g as
one scalar expression DAG) and emits, through a :class:`~.range_analysis.ProgramBuilder`, the
update documented in ``host_tools.compiler``'s module docstring: clamped inputs, sin/cos, the
weight w, the friction model (with the Stribeck decay of :func:`stribeck_decay_plan`, or the
logistic of :func:`sigmoid_plan`), the residual recursion and its error bound, the thresholds
(fixed, or following the motion) and their tests, and g(q).  Also the validated
per-joint ranges it is given (:class:`JointLimits`) and what it hands to the assembly
(:class:`EmittedObserver`).  Formats and error propagation are the builder's; this module adds
only the bounds the builder cannot see (the residual's contraction, the friction branch at
rest, the Newton reciprocal's convergence, the sigmoid's sign near zero).  It must not allocate
registers (``host_tools.assembly``) or modify the dynamics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from jointguard.hdl.isa import Space
from jointguard.hdl.qformat import CURRENT_A, POSITION_COUNTS, VELOCITY_CPS, QFormat
from jointguard.hdl.sincos import CordicParameters

from .program import PARAM_UNITS, REGISTER_CODE_MAX, InputSpec, ObserverCompileError
from .range_analysis import ProgramBuilder, RangedValue, product_interval

__all__ = ["JointLimits", "EmittedObserver", "ObserverEmitter", "stribeck_decay_plan", "sigmoid_plan"]

#: The seed of the reciprocal 1/d, d = 1 + e in [1, 2]: r0 = 16/17 − (8/17)·e, the minimax linear
#: approximation, |1 − d·r0| <= 1/17 (equioscillation at d = 1, 1.5, 2).
_RECIPROCAL_SEED = (16.0 / 17.0, -8.0 / 17.0)
_SEED_ERROR = 1.0 / 17.0


@dataclass(frozen=True)
class JointLimits:
    """The validated ranges of one compilation (``compile_observer``), per joint where a list.

    Attributes
    ----------
    period_s : sample period T (s).
    gain_max_per_s : largest writable K (1/s).
    gain_per_s, contact_threshold_nm, collision_threshold_nm : initial K and thresholds.
    torque_limit_nm, velocity_limit_rad_s : the robot's limits (``Robot.torque_limits()``,
        ``Robot.velocity_limits()``).
    velocity_range_rad_s, velocity_range_cps : the velocity input clamp (rad/s, counts/s).
    current_range_a : the current input clamp (A).
    torque_clamp_nm : τ_clamp, the disturbance and residual clamp.
    stribeck_velocity_rad_s : the configured v_s; stribeck_velocity_min_rad_s : its writable minimum.
    """

    period_s: float
    gain_max_per_s: float
    gain_per_s: list
    contact_threshold_nm: list
    collision_threshold_nm: list
    torque_limit_nm: object
    velocity_limit_rad_s: object
    velocity_range_rad_s: list
    velocity_range_cps: list
    current_range_a: list
    torque_clamp_nm: list
    stribeck_velocity_rad_s: list
    stribeck_velocity_min_rad_s: list


@dataclass
class EmittedObserver:
    """What the emission leaves for the assembly besides the builder's values and instructions.

    Attributes
    ----------
    limits : the :class:`JointLimits` it was emitted with.
    cordic : the sin/cos unit's parameters.
    inputs : the input slots (address order).
    params : {(kind, joint): the parameter's value}.
    state : {"residual": [...], "momentum_prev": [...]}: the state values per joint.
    tails : per joint, the bounds ``error``, ``residual_error``, ``momentum_error``,
        ``bias_error`` and the joint's name ``jname``.
    residual_format, detection_format : formats of the residual and of the thresholded value.
    polynomial_degree : degree of the Horner polynomial of w ("exact"; 0 for "euler").
    stribeck : the EXPNEG plan with ``decay_error_bound`` per joint; empty for "paper".
    sigmoid : the logistic plan (:func:`sigmoid_plan`) with ``logistic_error_bound`` per joint;
        empty unless "sigmoid".
    gravity_format, gravity_error_bound_nm : the g(q) outputs (None, () without gravity).
    """

    limits: JointLimits
    cordic: CordicParameters
    inputs: list
    params: dict
    state: dict
    tails: dict
    residual_format: QFormat
    detection_format: QFormat
    polynomial_degree: int
    stribeck: dict
    gravity_format: QFormat | None
    gravity_error_bound_nm: tuple
    sigmoid: dict


def _register_format(fmt: QFormat, high: float) -> QFormat:
    """``fmt`` (a W-bit format sized for the range [0, high]) with fewer fraction bits where
    needed so that every writable code fits :data:`REGISTER_CODE_MAX`; the word stays W bits."""
    frac = fmt.frac_bits
    while frac > -fmt.int_bits and math.floor(high * math.ldexp(1.0, frac) + 1e-9) > REGISTER_CODE_MAX:
        frac -= 1
    return fmt if frac == fmt.frac_bits else QFormat(fmt.width - 1 - frac, frac)


def _rounding(v: RangedValue) -> float:
    """Half an LSB of ``v``'s format: the rounding of the instruction that wrote it."""
    return math.ldexp(1.0, -(v.fmt.frac_bits + 1))


def _sin_cos_nodes(nodes, q_names):
    """{joint: needs sin/cos} and a check that q appears only inside sin/cos."""
    used = set()
    for node in nodes:
        if node.op in ("sin", "cos"):
            arg = node.args[0]
            if arg.op != "var" or arg.name not in q_names:
                raise ObserverCompileError(
                    f"the dynamics take {node.op} of {arg!r}; the engine's sin/cos unit takes joint angles only")
            used.add(q_names[arg.name])
        elif node.op not in ("const", "var"):
            for arg in node.args:
                if arg.op == "var" and arg.name in q_names:
                    raise ObserverCompileError(
                        f"joint angle {arg.name} enters the dynamics outside sin/cos (a prismatic joint?); "
                        "the engine supports revolute chains")
    return used


def _output_owner(graph, outputs, names):
    """{node index: the name of the first output it feeds} (for the names of constants and
    temporaries)."""
    owner = {}
    for node, name in zip(outputs, names):
        for anc in graph.ancestors([node]):
            owner.setdefault(anc.index, name)
    return owner


def stribeck_decay_plan(word_width: int) -> dict:
    """How the program evaluates the Stribeck decay ``e^{−y}``, y = (q̇/v_s)² (``host_tools.compiler``'s
    module docstring).

    Returns ``{"x_cut", "cutoff", "squarings", "degree", "coefficients", "taylor_error",
    "cutoff_error", "error_estimate"}``: the clamp of |q̇/v_s| (x_cut, representable in 16
    fraction bits) and Y = x_cut²; S squarings of a degree-D polynomial
    ``Σ_j coefficients[j]·y^j`` (the Taylor series of e^{−y/2^S}); the Taylor remainder
    ``(Y/2^S)^{D+1}/(D+1)!`` plus the coefficients' rounding to double (each within 2^−53
    relative: 1/j! and powers of two), the cut-off e^{−Y}, and the plan's estimate of the whole
    (2^S times the remainder and one rounding of the squared word, plus the cut-off).  The
    compiler's range analysis propagates the real errors; this only chooses S and D: the fewest
    instructions (S + 2D) with the estimate at most 2^−(W−10).
    """
    w = int(word_width)
    target = math.ldexp(1.0, -(w - 10))
    x_cut = math.ceil(math.sqrt(math.log(4.0 / target)) * 65536.0) / 65536.0
    y_cut = x_cut * x_cut
    cutoff_error = math.exp(-y_cut)
    rounding = math.ldexp(1.0, -(w - 1))
    best = None
    for s in range(0, 24):
        z = math.ldexp(y_cut, -s)
        for d in range(1, 24):
            taylor = z ** (d + 1) / math.factorial(d + 1) + math.ldexp(math.exp(z), -52)
            estimate = math.ldexp(taylor + rounding, s) + cutoff_error
            if estimate <= target:
                key = (s + 2 * d, estimate)
                if best is None or key < best[0]:
                    best = (key, s, d, taylor, estimate)
                break
    if best is None:        # pragma: no cover - W >= 32 always has a plan
        raise ObserverCompileError(f"no polynomial plan for e^-y at word_width = {w}")
    _, s, d, taylor, estimate = best
    coefficients = [(-1.0) ** j / math.factorial(j) * math.ldexp(1.0, -s * j) for j in range(d + 1)]
    return {"x_cut": x_cut, "cutoff": y_cut, "squarings": s, "degree": d, "coefficients": coefficients,
            "taylor_error": taylor, "cutoff_error": cutoff_error, "error_estimate": estimate}


def sigmoid_plan(word_width: int) -> dict:
    """How the program evaluates the logistic σ(x) = 1/(1 + e^{−x}) of the sigmoid friction
    (``host_tools.compiler``'s module docstring).

    σ(x) = 1/2 + sgn(x)·(1/(1 + e) − 1/2) with e = e^{−|x|}: the EXPNEG of
    :func:`stribeck_decay_plan` (its y is |x| here, clamped at Y = ``cutoff``), then the
    reciprocal of d = 1 + e by ``newton_iterations`` N Newton steps r ← r + r·(1 − d·r) from the
    seed r0 = ``seed[0]`` + ``seed[1]``·e, whose error ε = 1 − d·r0 is at most ``seed_error``
    (1/17) and squares each step.  Returns the EXPNEG plan's entries plus ``seed``,
    ``seed_error``, ``newton_iterations`` and ``newton_error`` (the estimate of |ε_N| with one
    2^−(W−6) rounding per step): the fewest steps with the estimate at most 2^−(W−10)/4.  The
    range analysis bounds the real roundings (``logistic_error_bound`` per joint).
    """
    w = int(word_width)
    plan = stribeck_decay_plan(w)
    target = math.ldexp(1.0, -(w - 10)) / 4
    steps, eps = 0, _SEED_ERROR
    while eps > target:
        eps = eps * eps + math.ldexp(1.0, -(w - 6))
        steps += 1
    if plan["squarings"] < 1:       # pragma: no cover - W >= 32 always squares: e >= 0, d >= 1
        raise ObserverCompileError(f"internal: the sigmoid needs EXPNEG with squarings at word_width = {w}")
    keep = ("cutoff", "squarings", "degree", "coefficients", "taylor_error", "cutoff_error")
    return {**{k: plan[k] for k in keep}, "seed": _RECIPROCAL_SEED, "seed_error": _SEED_ERROR,
            "newton_iterations": steps, "newton_error": eps}


class ObserverEmitter:
    """Emits one robot's observer update (and g(q)) into ``builder``, in program order.

    Parameters
    ----------
    builder : the :class:`~.range_analysis.ProgramBuilder` that receives the instructions.
    robot : jointguard.sim.robot.Robot (revolute joints, checked by the caller).
    dyn : its ``sim.dynamics.Dynamics``.
    config : the ``sim.observer_config.ObserverConfig`` (integration, friction kind, rest rule,
        compensation, per-joint friction parameters).
    limits : the validated :class:`JointLimits`.

    :meth:`emit` runs once; the per-joint state (parameters, clamped inputs, sin/cos, weights,
    the DAG's values, the residual state and the bounds) lives on the instance meanwhile.
    """

    def __init__(self, builder: ProgramBuilder, robot, dyn, config, limits: JointLimits):
        self.b = builder
        self.robot, self.dyn, self.config, self.limits = robot, dyn, config, limits
        self.n = robot.n_dof
        self.cordic = CordicParameters.for_word(builder.W)
        self.q_names = {v.name: i for i, v in enumerate(dyn.q_vars)}
        self.qd_names = {v.name: i for i, v in enumerate(dyn.qd_vars)}
        self.trig_joints = _sin_cos_nodes(dyn.graph.ancestors(dyn.momentum_nodes + dyn.observer_bias_nodes
                                                              + dyn.gravity_nodes), self.q_names)
        out_names = [f"momentum p{i}" for i in range(self.n)] + [f"bias β{i}" for i in range(self.n)]
        self.owner = _output_owner(dyn.graph, dyn.momentum_nodes + dyn.observer_bias_nodes + dyn.gravity_nodes,
                                   out_names + [f"gravity g{i}" for i in range(self.n)])
        self.inputs: list[InputSpec] = []
        self.params: dict[tuple[str, int], RangedValue] = {}
        self.velocity, self.velocity_cps, self.current, self.trig = [], [], [], {}
        self.weights, self.poly_degree = [], 0
        self.stribeck_plan = stribeck_decay_plan(builder.W) if config.friction_kind == "stribeck" else {}
        self.sigmoid_plan = sigmoid_plan(builder.W) if config.friction_kind == "sigmoid" else {}
        self.decay_errors, self.logistic_errors = [], []
        self.mapped: dict[int, RangedValue] = {}
        self.consts: dict[int, RangedValue] = {}
        self.p_index = {node.index: i for i, node in enumerate(dyn.momentum_nodes)}
        self.b_index = {node.index: i for i, node in enumerate(dyn.observer_bias_nodes)}
        self.g_index = {node.index: i for i, node in enumerate(dyn.gravity_nodes)}
        self.state = {"residual": [None] * self.n, "momentum_prev": [None] * self.n}
        self.tails = {}

    # ---------------------------------------------------------------- the whole update
    def emit(self, gravity: bool) -> EmittedObserver:
        """Emit the observer, then g(q) if ``gravity`` (its instructions come after the
        observer's, whose formats and bounds are those of a program without it)."""
        b, tau_clamp = self.b, self.limits.torque_clamp_nm
        in_cur, in_pos, in_vel = self._inputs()
        self.residual_fmt, _, _ = b.fit("residual", "N·m", -2 * max(tau_clamp), 2 * max(tau_clamp), 0.0)
        self.gain_fmt, _, _ = b.fit("gain K", "1/s", 0.0, self.limits.gain_max_per_s, 0.0)
        self._clamped_inputs(in_cur, in_vel)
        self._sin_cos(in_pos)
        self._weights()
        if self.config.friction_compensation == "comparison":
            self.detection_fmt, _, _ = b.fit("detection r + τ_f", "N·m", -3 * max(tau_clamp), 3 * max(tau_clamp),
                                             1e-6)
        else:
            self.detection_fmt = self.residual_fmt
        self._observer()
        gravity_fmt, gravity_errors = self._gravity() if gravity else (None, ())
        plan = self.stribeck_plan
        if plan:
            plan = {k: v for k, v in plan.items() if k != "coefficients"} | {
                "coefficients": tuple(plan["coefficients"]), "decay_error_bound": tuple(self.decay_errors)}
        logistic = self.sigmoid_plan
        if logistic:
            logistic = {k: v for k, v in logistic.items() if k != "coefficients"} | {
                "coefficients": tuple(logistic["coefficients"]), "logistic_error_bound": tuple(self.logistic_errors)}
        return EmittedObserver(
            limits=self.limits, cordic=self.cordic, inputs=self.inputs, params=self.params, state=self.state,
            tails=self.tails, residual_format=self.residual_fmt, detection_format=self.detection_fmt,
            polynomial_degree=self.poly_degree, stribeck=plan, gravity_format=gravity_fmt,
            gravity_error_bound_nm=gravity_errors, sigmoid=logistic)

    # ---------------------------------------------------------------- inputs, sin/cos, w
    def _inputs(self):
        """The input slots (address order: currents, positions, velocities) and their values."""
        b, n = self.b, self.n
        cur_in, pos_in, vel_in = [], [], []
        for i in range(n):
            self.inputs.append(InputSpec("current", i, i, CURRENT_A, "A"))
            cur_in.append(b.leaf("input", CURRENT_A, CURRENT_A.min_value, CURRENT_A.max_value, 0.0, f"current{i}",
                                 "A"))
        for i in range(n):
            self.inputs.append(InputSpec("position", i, n + i, POSITION_COUNTS, "counts"))
            pos_in.append(b.leaf("input", POSITION_COUNTS, POSITION_COUNTS.min_value, POSITION_COUNTS.max_value,
                                 0.0, f"position{i}", "counts"))
        for i in range(n):
            self.inputs.append(InputSpec("velocity", i, 2 * n + i, VELOCITY_CPS, "rad/s"))
            vel_in.append(b.leaf("input", VELOCITY_CPS, VELOCITY_CPS.min_value, VELOCITY_CPS.max_value, 0.0,
                                 f"velocity{i}", "rad/s"))
        for k, v in enumerate(cur_in + pos_in + vel_in):
            v.loc = (Space.INPUT, k)
        return cur_in, pos_in, vel_in

    def _clamped_inputs(self, cur_in, vel_in):
        # The inputs are codes that round the physical current and velocity the float observer sees:
        # half an LSB of error each.  The velocity code itself stays exact (error 0): it decides
        # signs and "at rest" like the float observer does (the compiler's docstring: the band edge).
        b, limits = self.b, self.limits
        for i, joint in enumerate(self.robot.joints):
            cpr = joint.counts_per_joint_rev
            vbound = b.const(math.floor(limits.velocity_range_cps[i] / VELOCITY_CPS.lsb) * VELOCITY_CPS.lsb,
                             f"velocity clamp{i}", "counts/s", fmt=VELOCITY_CPS)
            vc = b.clamp(vel_in[i], vbound, f"velocity{i} (counts/s)", "counts/s", fmt=VELOCITY_CPS)
            vc.error = 0.5 * VELOCITY_CPS.lsb
            self.velocity.append(b.mul(vc, b.const(2 * math.pi / cpr, f"2π/cpr[{i}]", "rad/count"),
                                       f"velocity q̇{i}", "rad/s"))
            vc.error = 0.0
            self.velocity_cps.append(vc)
            ibound = b.const(math.floor(limits.current_range_a[i] / CURRENT_A.lsb) * CURRENT_A.lsb,
                             f"current clamp{i}", "A", fmt=CURRENT_A)
            c = b.clamp(cur_in[i], ibound, f"current i_m{i}", "A", fmt=CURRENT_A)
            c.error = 0.5 * CURRENT_A.lsb
            self.current.append(c)

    def _sin_cos(self, pos_in):
        """One SINCOS per joint the model uses; the phase scaling's error over the joint's range."""
        b, cordic, W = self.b, self.cordic, self.b.W
        for i in sorted(self.trig_joints):
            cpr = self.robot.joints[i].counts_per_joint_rev
            p_bits = cordic.phase_bits
            shift = int(math.floor(W - 3 - p_bits + math.log2(cpr)))
            scale = round(math.ldexp(1.0, p_bits + shift) / cpr)
            while scale >= 1 << (W - 2):
                shift -= 1
                scale = round(math.ldexp(1.0, p_bits + shift) / cpr)
            lo, hi = self.robot.joints[i].position_limits
            counts_max = max(abs(lo), abs(hi)) / (2 * math.pi) * cpr + 1
            phase_err_turns = counts_max * abs(scale - math.ldexp(1.0, p_bits + shift) / cpr) \
                / math.ldexp(1.0, p_bits + shift) + math.ldexp(1.0, -(p_bits + 1))
            err = cordic.error_bound() + 2 * math.pi * phase_err_turns
            fmt = cordic.output_format
            sin_v = b.leaf("trig", fmt, -1.0, 1.0, err, f"sin q{i}", "")
            cos_v = b.leaf("trig", fmt, -1.0, 1.0, err, f"cos q{i}", "")
            if 1.0 + err > fmt.max_value:
                raise ObserverCompileError("internal: sin/cos format")
            const = b.raw_const(scale, f"phase scale{i} (2^{p_bits + shift}/{cpr})")
            b.sincos(sin_v, cos_v, pos_in[i], const, shift, f"sin/cos q{i}")
            self.trig[("sin", i)], self.trig[("cos", i)] = sin_v, cos_v

    def _weights(self):
        """w per joint from the K register: K·T ("euler") or 1 − e^{−KT} by Horner ("exact")."""
        b, W, limits = self.b, self.b.W, self.limits
        period_c = b.const(limits.period_s, "T", "s")
        w_trunc = 0.0
        x_max = limits.gain_max_per_s * limits.period_s
        integration = self.config.integration
        if integration == "exact":
            target = math.ldexp(1.0, -(W - 2))
            self.poly_degree = 1
            while x_max ** (self.poly_degree + 1) / math.factorial(self.poly_degree + 1) > target:
                self.poly_degree += 1
            w_trunc = x_max ** (self.poly_degree + 1) / math.factorial(self.poly_degree + 1)
        poly_degree = self.poly_degree
        for i in range(self.n):
            k_param = self._param("gain_per_s", i, self.gain_fmt, limits.gain_max_per_s, limits.gain_per_s[i])
            x = b.mul(k_param, period_c, f"K·T[{i}]", "")
            if integration == "euler":
                self.weights.append(x)
                continue
            # w = 1 − e^{−x} = x·(c_1 + x·(c_2 + … + x·c_D)),  c_j = (−1)^{j+1}/j!  (Horner)
            h = b.const((-1.0) ** (poly_degree + 1) / math.factorial(poly_degree), f"c{poly_degree}", "")
            for k in range(poly_degree - 1, 0, -1):
                prod = b.mul(x, h, f"K·T·h{k + 1}[{i}]", "")
                h = b.add(b.const((-1.0) ** (k + 1) / math.factorial(k), f"c{k}", ""), prod, f"h{k}[{i}]", "")
            w = b.mul(x, h, f"w[{i}]", "")
            w.error += w_trunc
            self.weights.append(w)

    # ---------------------------------------------------------------- run-time registers
    def _param(self, kind, i, fmt, high, init):
        """The run-time register ``kind`` of joint ``i``: writable range [0, high], initial value
        ``init``, format ``fmt`` narrowed to 32-bit codes."""
        fmt = _register_format(fmt, high)
        code = fmt.to_int(init, saturate=True)
        hi_code = int(math.floor(high / fmt.lsb + 1e-9))
        if not 0 <= code <= hi_code:
            raise ObserverCompileError(
                f"{kind} of joint '{self.robot.joints[i].name}' = {init:g} {PARAM_UNITS[kind]} outside its "
                f"writable range [0, {high:g}] {PARAM_UNITS[kind]}")
        # format interval: the writable range; error interval: the programmed (nominal) value
        v = self.b.leaf("param", fmt, 0.0, hi_code * fmt.lsb, abs(code * fmt.lsb - init), f"{kind}[{i}]",
                        PARAM_UNITS[kind], mag=hi_code * fmt.lsb, elow=init, ehigh=init)
        v.code = (code, hi_code, init)
        self.params[(kind, i)] = v
        return v

    # ---------------------------------------------------------------- friction
    def _expneg(self, i, y, plan):
        """EXPNEG(y) ≈ e^{−y}, y in [0, Y] (the compiler's docstring): the degree-D polynomial of
        e^{−y/2^S}, S squarings; the result's error is against e^{−y} of the unclamped y."""
        b = self.b
        coefficients = plan["coefficients"]
        degree, squarings = plan["degree"], plan["squarings"]
        h = b.const(coefficients[degree], f"EXPNEG c{degree}", "")
        for j in range(degree - 1, -1, -1):
            c_j = b.const(coefficients[j], f"EXPNEG c{j}", "")
            # the sum's format, from the product's range: the product needs no finer fraction
            low, high = product_interval(y.low, y.high, h.low, h.high)
            total_fmt, _, _ = b.fit("", "", c_j.low + low, c_j.high + high, y.mag * h.mag)
            prod = b.mul(y, h, f"y·e{j + 1}[{i}]", "", frac_cap=total_fmt.frac_bits + b.RESCALE_GUARD)
            h = b.add(c_j, prod, f"e{j}[{i}]", "")
        # h stands for e^{−y/2^S} now: its exact range, and the polynomial's error added
        b.tighten(h, math.exp(-plan["cutoff"] * math.ldexp(1.0, -squarings)), 1.0, h.error + plan["taylor_error"])
        for j in range(squarings):
            h = b.square(h, f"e^(−y/2^{squarings - 1 - j})[{i}]", "")
        # ... and e^{−y} of the unclamped y: the cut-off error
        b.tighten(h, 0.0, 1.0, h.error + plan["cutoff_error"])
        return h

    def _sigmoid_curve(self, i, fr, qd):
        """A·(σ(α(q̇ + φ)) − σ(αφ)) (Gaz et al.; the compiler's docstring: the logistic), with A,
        α, φ of ``fr`` (compile-time constants)."""
        b, plan = self.b, self.sigmoid_plan

        def lsb(v):             # one full LSB per rounding: its own and any operand rescaling
            return 2 * _rounding(v)

        amplitude, alpha, offset = fr.sigmoid_amplitude_nm, fr.sigmoid_steepness_s_rad, fr.sigmoid_offset_rad_s
        x = b.mul(qd, b.const(alpha, f"sigmoid α[{i}]", "s/rad"), f"α·q̇[{i}]", "")
        if offset != 0.0:
            x = b.add(x, b.const(alpha * offset, f"sigmoid α·φ[{i}]", ""), f"α(q̇ + φ)[{i}]", "")
        x = b.clamp(x, b.const(plan["cutoff"], "sigmoid cut-off Y", ""), f"clamped α(q̇ + φ)[{i}]", "")
        e = self._expneg(i, b.absolute(x, f"|α(q̇ + φ)|[{i}]", ""), plan)
        one = b.const(1.0, "one", "")
        d = b.add(one, e, f"1 + e^(−|x|)[{i}]", "")
        c0, c1 = (b.const(c, f"reciprocal seed {c:.6f}", "") for c in plan["seed"])
        seed_product = b.mul(e, c1, f"seed slope·e[{i}]", "")
        r = b.add(c0, seed_product, f"1/d seed[{i}]", "")
        # ε = 1 − d·r at the seed: the quadratic g(e) = 1 − (1 + e)(c0 + c1·e) over the fixed e's
        # range (ends and vertex), plus the roundings of the seed and of d
        e_lo, e_hi = e.low - e.error, e.high + e.error
        c0_value, c1_value = c0.code * c0.fmt.lsb, c1.code * c1.fmt.lsb

        def g(t):
            return 1.0 - (1.0 + t) * (c0_value + c1_value * t)

        vertex = -(c0_value + c1_value) / (2 * c1_value)
        ends = [e_lo, e_hi] + ([vertex] if e_lo < vertex < e_hi else [])
        d_max = d.mag
        eps = max(abs(g(t)) for t in ends) + lsb(d) + d_max * (lsb(r) + lsb(seed_product))
        for k in range(plan["newton_iterations"]):
            t = b.mul(d, r, f"d·r{k}[{i}]", "")
            u = b.sub(one, t, f"1 − d·r{k}[{i}]", "")
            v = b.mul(r, u, f"r{k}·(1 − d·r{k})[{i}]", "")
            r = b.add(r, v, f"1/d step {k + 1}[{i}]", "")
            # ε' = ε² + (1 − ε)(ρ_t − ρ_u) − d(ρ_v + ρ_r): Newton's squaring and this step's roundings
            eps = eps * eps + (1 + eps) * (lsb(t) + lsb(u)) + d_max * (lsb(v) + lsb(r))
            # r stands for σ(|x|) = 1/(1 + e^{−|x|}) in [1/2, 1]: |r − 1/d| <= |ε|/d <= |ε|, and
            # 1/d is 1-Lipschitz in d >= 1 (d = rnd(1 + e) >= 1: e is a square, 1 is exact)
            b.tighten(r, 0.5, 1.0, eps + d.error)
        self.logistic_errors.append(r.error)
        half = b.const(0.5, "one half", "")
        excess = b.sub(r, half, f"σ(|x|) − 1/2 [{i}]", "")
        scaled = b.mul(b.const(amplitude, f"sigmoid A[{i}]", "N·m"), excess, f"A·(σ(|x|) − 1/2)[{i}]", "N·m")
        # the sign of an inexact x: where it can differ from the exact one, |x_exact| <= x.error and
        # both values are within A·x.error/4 of 0 (σ' <= 1/4)
        curve = b.sgnsel(x, scaled, f"sigmoid curve[{i}]", "N·m",
                         error=scaled.error + 0.5 * abs(amplitude) * x.error)
        if offset != 0.0:
            shift = amplitude * (0.5 - 1.0 / (1.0 + math.exp(-alpha * offset)))
            curve = b.add(curve, b.const(shift, f"A·(1/2 − σ(αφ))[{i}]", "N·m"), f"sigmoid friction[{i}]",
                          "N·m")
        return curve

    def _stribeck_level(self, i, coulomb, static, inverse_vs, qd):
        """L = τ_c + (τ_s − τ_c)·e^{−(q̇/v_s)²} (the compiler's docstring: EXPNEG)."""
        b, plan = self.b, self.stribeck_plan
        x = b.mul(qd, inverse_vs, f"q̇/v_s[{i}]", "")
        x_cut = b.const(plan["x_cut"], "Stribeck cut-off x_cut", "")
        x = b.clamp(x, x_cut, f"clamped q̇/v_s[{i}]", "")
        y = b.square(x, f"(q̇/v_s)²[{i}]", "")
        h = self._expneg(i, y, plan)
        self.decay_errors.append(h.error)
        amplitude = b.sub(static, coulomb, f"τ_s − τ_c [{i}]", "N·m")
        excess = b.mul(amplitude, h, f"Stribeck excess[{i}]", "N·m")
        return b.add(coulomb, excess, f"Stribeck level[{i}]", "N·m")

    # ---------------------------------------------------------------- the dynamics DAG
    def _operand(self, node):
        if node.op == "const":
            if node.index not in self.consts:
                self.consts[node.index] = self.b.const(node.value,
                                                       f"constant {node.value:.6g} (in {self.owner[node.index]})", "")
            return self.consts[node.index]
        if node.op == "var":
            if node.name in self.qd_names:
                return self.velocity[self.qd_names[node.name]]
            raise ObserverCompileError(f"internal: variable {node.name} outside sin/cos")
        return self.mapped[node.index]

    def _name_of(self, node):
        if node.index in self.p_index:
            return f"momentum p{self.p_index[node.index]}", "N·m·s"
        if node.index in self.b_index:
            return f"bias β{self.b_index[node.index]}", "N·m"
        if node.index in self.g_index:
            return f"gravity g{self.g_index[node.index]} (before rescaling)", "N·m"
        return f"t{node.index} (in {self.owner[node.index]})", ""

    def _emit_node(self, node):
        b, mapped = self.b, self.mapped
        name, unit = self._name_of(node)
        if node.op in ("sin", "cos"):
            mapped[node.index] = self.trig[(node.op, self.q_names[node.args[0].name])]
        elif node.op == "neg":
            a = self._operand(node.args[0])
            mapped[node.index] = b.sub(b.const(0.0, "zero", unit, fmt=a.fmt), a, name, unit)
        else:
            a, c = self._operand(node.args[0]), self._operand(node.args[1])
            if node.op == "mul":
                mapped[node.index] = b.mul(a, c, name, unit)
            elif node.op == "add":
                mapped[node.index] = b.add(a, c, name, unit)
            else:
                mapped[node.index] = b.sub(a, c, name, unit)

    def _observer(self):
        """The DAG of p and β in order; each joint's observer as soon as its p_i and β_i exist."""
        dyn, mapped, n = self.dyn, self.mapped, self.n
        done_p, done_b, finished = set(), set(), set()
        for node in dyn.graph.ancestors(dyn.momentum_nodes + dyn.observer_bias_nodes):
            if node.op in ("const", "var"):
                continue
            self._emit_node(node)
            if node.index in self.p_index:
                done_p.add(self.p_index[node.index])
            if node.index in self.b_index:
                done_b.add(self.b_index[node.index])
            for i in sorted((done_p & done_b) - finished):
                finished.add(i)
                self._joint_tail(i, mapped[dyn.momentum_nodes[i].index], mapped[dyn.observer_bias_nodes[i].index])
        # outputs that are leaves of the DAG (a constant or a velocity) never pass the loop above
        for i in range(n):
            if i not in finished:
                for nodes_list, done in ((dyn.momentum_nodes, done_p), (dyn.observer_bias_nodes, done_b)):
                    node = nodes_list[i]
                    if node.index not in mapped:
                        src = self._operand(node) if node.op in ("const", "var") else mapped[node.index]
                        zero = self.b.const(0.0, "zero", "", fmt=src.fmt)
                        mapped[node.index] = self.b.add(src, zero, self._name_of(node)[0], self._name_of(node)[1])
                finished.add(i)
                self._joint_tail(i, mapped[dyn.momentum_nodes[i].index], mapped[dyn.observer_bias_nodes[i].index])

    def _gravity(self):
        """g(q) per joint, exported in one common format; returns (format, error bounds)."""
        b, dyn, n = self.b, self.dyn, self.n
        for node in dyn.graph.ancestors(dyn.gravity_nodes):
            if node.op not in ("const", "var") and node.index not in self.mapped:
                self._emit_node(node)
        sources = []
        for i, node in enumerate(dyn.gravity_nodes):
            sources.append(self._operand(node) if node.op in ("const", "var") else self.mapped[node.index])
        peak = max(max(abs(v.low), abs(v.high)) + v.error for v in sources)
        gravity_fmt, _, _ = b.fit("gravity g(q)", "N·m", -peak, peak, 0.0)
        errors = []
        for i, src in enumerate(sources):
            zero = b.const(0.0, "zero", "N·m", fmt=src.fmt)
            out = b.add(src, zero, f"gravity g{i}", "N·m", fmt=gravity_fmt, export=n + 1 + i)
            errors.append(out.error)
        return gravity_fmt, tuple(errors)

    # ---------------------------------------------------------------- one joint's observer
    def _joint_tail(self, i, p_val, beta_val):
        """Friction, residual recursion, detection and their bounds for joint ``i``, from its
        momentum ``p_val`` and bias ``beta_val``."""
        b, robot, limits, config = self.b, self.robot, self.limits, self.config
        period, tau_clamp = limits.period_s, limits.torque_clamp_nm
        torque_limit, v_limit = limits.torque_limit_nm, limits.velocity_limit_rad_s
        friction_compensation, friction_kind = config.friction_compensation, config.friction_kind
        residual_fmt, detection_fmt, velocity = self.residual_fmt, self.detection_fmt, self.velocity
        rho = _rounding
        jname = robot.joints[i].name
        kt = b.const(robot.joints[i].torque_per_amp_nm_a, f"n·Tc[{i}]", "N·m/A")
        tau_m = b.mul(kt, self.current[i], f"motor torque τ_m{i}", "N·m")
        fr = config.friction[i]
        use_friction = friction_compensation != "none"
        nominal = (lambda value: value) if use_friction else (lambda value: 0.0)
        c_init, vis_init, s_init = nominal(fr.coulomb_nm), nominal(fr.viscous_nm_s_rad), nominal(fr.static_nm)
        c_high = max(float(torque_limit[i]), 2 * c_init)
        s_high = max(float(torque_limit[i]), 2 * s_init)
        vis_high = max(float(torque_limit[i]) / v_limit[i], 2 * vis_init)
        inv_high = 1.0 / limits.stribeck_velocity_min_rad_s[i]
        c_fmt, _, _ = b.fit(f"coulomb_nm[{i}]", "N·m", 0.0, c_high, 0.0)
        s_fmt, _, _ = b.fit(f"static_nm[{i}]", "N·m", 0.0, s_high, 0.0)
        vis_fmt, _, _ = b.fit(f"viscous_nm_s_rad[{i}]", "N·m·s/rad", 0.0, vis_high, 0.0)
        inv_fmt, _, _ = b.fit(f"inverse_stribeck_velocity_s_rad[{i}]", "s/rad", 0.0, inv_high, 0.0)
        coulomb = self._param("coulomb_nm", i, c_fmt, c_high, c_init)
        viscous = self._param("viscous_nm_s_rad", i, vis_fmt, vis_high, vis_init)
        to_cps = robot.joints[i].counts_per_joint_rev / (2 * math.pi)
        band = self._param("zero_velocity_band_cps", i, VELOCITY_CPS, limits.velocity_range_cps[i],
                           min(fr.zero_velocity_band_rad_s * to_cps, limits.velocity_range_cps[i]))
        static = self._param("static_nm", i, s_fmt, s_high, s_init)
        inverse_vs = self._param("inverse_stribeck_velocity_s_rad", i, inv_fmt, inv_high,
                                 nominal(1.0 / limits.stribeck_velocity_rad_s[i]))
        applied = b.add(tau_m, beta_val, f"τ_m + β [{i}]", "N·m")
        tau_f = None
        u = applied
        if use_friction and friction_kind == "sigmoid":
            # continuous, 0 at v = 0 by construction: no band and no stick branch (sim.friction)
            curve = self._sigmoid_curve(i, fr, velocity[i])
            t_v = b.mul(viscous, velocity[i], f"viscous friction[{i}]", "N·m")
            tau_f = b.add(curve, t_v, f"friction τ_f{i}", "N·m")
            if friction_compensation == "integrand":
                u = b.sub(applied, tau_f, f"known torque u{i}", "N·m")
        elif use_friction:
            if friction_kind == "stribeck":
                level = self._stribeck_level(i, coulomb, static, inverse_vs, velocity[i])
            else:
                level = coulomb
            sliding = b.sgnsel(self.velocity_cps[i], level, f"Coulomb friction[{i}]", "N·m")
            t_v = b.mul(viscous, velocity[i], f"viscous friction[{i}]", "N·m")
            moving = b.add(sliding, t_v, f"sliding friction[{i}]", "N·m")
            if config.rest_friction == "stiction":
                b.test(static, coulomb, f"τ_s > τ_c [{i}]")
                break_away = b.csel(static, coulomb, f"break-away max(τ_s, τ_c) [{i}]", "N·m")
                at_rest = b.clamp(applied, break_away, f"stick friction[{i}]", "N·m")
                rest_error = break_away.error + rho(at_rest)
            else:
                at_rest = b.const(0.0, "zero", "N·m", fmt=moving.fmt)
                rest_error = 0.0
            b.test(self.velocity_cps[i], band, f"moving: |v| > band [{i}]")
            tau_f = b.csel(moving, at_rest, f"friction τ_f{i}", "N·m")
            if friction_compensation == "integrand":
                u = b.sub(applied, tau_f, f"known torque u{i}", "N·m")
                # u − u_exact: at rest a − clip(a, ±b) is 1-Lipschitz in a and in b, so the error
                # of a enters once (the generic rule counts it in a and in τ_f)
                u.error = min(u.error, applied.error + max(moving.error, rest_error) + rho(tau_f) + rho(u))
        thresholds, threshold_error = self._motion_thresholds(i, tau_m)
        p_prev = b.leaf("state", p_val.fmt, p_val.low, p_val.high, p_val.error, f"p_prev{i}", "N·m·s")
        r_state = b.leaf("state", residual_fmt, -tau_clamp[i], tau_clamp[i], 0.0, f"residual r{i}", "N·m",
                         mag=tau_clamp[i])
        dp = b.sub(p_val, p_prev, f"Δp{i}", "N·m·s", gate=True)
        b.add(p_val, b.const(0.0, "zero", "N·m·s", fmt=p_val.fmt), f"p_prev{i} ← p{i}", "N·m·s", dst=p_prev)
        inv_t = b.const(1.0 / period, "1/T", "1/s")
        rate = b.mul(dp, inv_t, f"Δp/T[{i}]", "N·m")
        dist = b.sub(rate, u, f"disturbance d{i}", "N·m")
        tc = b.const(math.floor(tau_clamp[i] / residual_fmt.lsb) * residual_fmt.lsb, f"τ_clamp{i}", "N·m",
                     fmt=residual_fmt)
        dist_c = b.clamp(dist, tc, f"clamped disturbance d{i}", "N·m", fmt=residual_fmt)
        nan = math.nan      # errors of the state recursion: computed below, not per node
        diff = b.sub(dist_c, r_state, f"d − r [{i}]", "N·m", gate=True, error=nan)
        incr = b.mul(self.weights[i], diff, f"w·(d − r) [{i}]", "N·m", error=nan)
        total = b.add(incr, r_state, f"r + w·(d − r) [{i}]", "N·m", gate=True, error=nan)
        b.clamp(total, tc, f"residual r{i}", "N·m", dst=r_state, export=i + 1)
        self.state["residual"][i], self.state["momentum_prev"][i] = r_state, p_prev
        # error of r (the compiler's docstring): contraction of the lag, telescoping momentum errors
        gain = limits.gain_per_s[i]
        w0 = -math.expm1(-gain * period) if config.integration == "exact" else gain * period
        e_p = p_val.error
        eta = (dp.mag * inv_t.error + 2 * e_p * inv_t.error + rho(rate) + u.error + rho(dist) + rho(dist_c))
        if w0 > 0:
            e_r = (2 * w0 * e_p / period + eta + rho(diff)
                   + (self.weights[i].error * 2 * tau_clamp[i] + rho(incr) + rho(total) + rho(r_state)) / w0)
        else:
            e_r = 0.0
        detect = r_state
        e_x = e_r
        if friction_compensation == "comparison":
            detect = b.add(r_state, tau_f, f"r + τ_f [{i}]", "N·m", error=e_r + tau_f.error,
                           fmt=detection_fmt)
            e_x = e_r + tau_f.error + rho(detect)
        if thresholds is None:          # fixed levels: the registers themselves
            for level in ("collision", "contact"):
                self._threshold_param(level, i)
            thresholds = {level: self.params[(f"{level}_threshold_nm", i)] for level in ("collision", "contact")}
        b.cmp(detect, thresholds["collision"], 2 * i + 1, f"collision test joint {i}")
        b.cmp(detect, thresholds["contact"], 2 * i, f"contact test joint {i}")
        self.tails[i] = dict(residual_error=e_r, error=e_x, momentum_error=e_p, bias_error=beta_val.error,
                             threshold_error=threshold_error, jname=jname)

    def _threshold_param(self, level, i):
        """The run-time register of ``level``'s threshold (c0) of joint ``i``: writable [0, τ_clamp]."""
        th_hi = self.limits.torque_clamp_nm[i]
        init = getattr(self.limits, f"{level}_threshold_nm")[i]
        return self._param(f"{level}_threshold_nm", i, self.detection_fmt, th_hi, min(init, th_hi))

    def _motion_thresholds(self, i, tau_m):
        """The thresholds of joint ``i`` that follow the motion, ``c0 + c1·|q̇| + c2·|τ_m|`` (c0 the
        register, c1 and c2 constants of the configuration), computed before the residual so that
        the tests still follow it at once; ``(None, 0.0)`` where both levels are fixed (c1 = c2 =
        0: the program of fixed thresholds, instruction for instruction).  Returns ({level:
        value}, the bound on |threshold − exact threshold| (N·m), largest of the two levels)."""
        b, config = self.b, self.config
        slopes = {level: config.threshold_slopes(level, i) for level in ("collision", "contact")}
        if not any(any(pair) for pair in slopes.values()):
            return None, 0.0
        magnitudes = {}
        out, error = {}, 0.0
        for level in ("collision", "contact"):
            threshold = self._threshold_param(level, i)
            error = max(error, threshold.error)
            for coefficient, source, what, unit in ((slopes[level][0], self.velocity[i], "|q̇|", "N·m·s/rad"),
                                                    (slopes[level][1], tau_m, "|τ_m|", "")):
                if coefficient == 0.0:
                    continue
                if what not in magnitudes:
                    magnitudes[what] = b.absolute(source, f"{what}{i}", source.unit)
                term = b.mul(b.const(coefficient, f"{level} threshold slope on {what} [{i}]", unit), magnitudes[what],
                             f"{level} threshold slope·{what} [{i}]", "N·m")
                threshold = b.add(threshold, term, f"{level} threshold [{i}]", "N·m")
            out[level] = threshold
            error = max(error, threshold.error)
        return out, error
