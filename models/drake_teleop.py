"""The teleoperation model as a Drake diagram, built from the same :class:`TeleopParams`.

This is an independent realisation used to check the CasADi model: the handle and the robot are
block diagrams of Drake ``Integrator``, ``MatrixGain`` and ``Adder`` systems wired as the
physics says (module docstring of :mod:`teleonudge.models.teleop`), Drake linearises them
(``FirstOrderTaylorApproximation``) and discretises them exactly (``DiscreteTimeApproximation``,
zero-order hold), and the channel delay is Drake's own ``DiscreteTimeDelay``. Only the linear
model is realised (free space, linear guidance): the nonlinear contact and saturating guidance
are checked against finite differences and the numpy path instead.

Drake's ``DiscreteTimeDelay(period, t, n)`` keeps t + 1 samples and outputs the oldest, so in
difference-equation form it delays by t + 1 steps; a channel delay of d steps uses t = d - 1.
"""

from __future__ import annotations

import numpy as np

from .params import TeleopParams, damping_from_ratio
from .teleop import StateLayout

__all__ = ["DrakeTeleopModel"]


def _diag(v: np.ndarray) -> np.ndarray:
    return np.diag(np.asarray(v, dtype=float))


class DrakeTeleopModel:
    """The linear teleoperation model at fixed theta as a discrete Drake system.

    ``A``, ``B`` (w.r.t. u_h), ``B_target`` (w.r.t. the target) and ``c`` are in the state
    coordinates of :class:`~teleonudge.models.teleop.StateLayout`; :meth:`step` advances the
    Drake system itself (its periodic discrete update)."""

    def __init__(self, params: TeleopParams, theta: np.ndarray) -> None:
        if not params.is_linear:
            raise ValueError(
                "the Drake realisation covers the linear model only: free space "
                "(no environment contacts) and guidance.saturation_distance = inf"
            )
        from pydrake.all import (  # noqa: F401 — imported here: pydrake is heavy
            DiagramBuilder,
            DiscreteTimeApproximation,
            DiscreteTimeDelay,
            FirstOrderTaylorApproximation,
        )

        self.params = params
        self.theta = np.asarray(theta, dtype=float).copy()
        self.n = params.dof
        self.d = params.delay_steps
        self.layout = StateLayout(self.n, self.d)
        n = self.n
        s_g, s_ws, s_hap = self.theta[0], self.theta[1], self.theta[2]
        self._scale = np.array([s_ws] * min(n, 3) + [1.0] * (n - min(n, 3)))
        self._rot = params.axis_rotation()
        self._offset = params.axis_offset()
        self._build(s_g, s_hap)

    # ---- building blocks ------------------------------------------------------------------

    def _per_axis(self, linear: float, angular: float) -> np.ndarray:
        lin = min(self.n, 3)
        return np.array([linear] * lin + [angular] * (self.n - lin), dtype=float)

    def _handle_diagram(self, s_g: float, s_hap: float):
        """Continuous handle: input [u_h, x_v, x_t_h] (3n), output [x_h, v_h] (2n)."""
        from pydrake.all import Adder, DiagramBuilder, Demultiplexer, Integrator, MatrixGain, Multiplexer

        p, n = self.params, self.n
        h, c, g, r = p.handle, p.coupling, p.guidance, p.resistance
        mass = self._per_axis(h.mass, h.inertia)
        device_d = self._per_axis(h.damping, h.angular_damping)
        center_k = self._per_axis(h.stiffness, h.angular_stiffness)
        coupling_k = self._per_axis(c.stiffness, c.angular_stiffness)
        coupling_d = self._per_axis(
            damping_from_ratio(c.stiffness, h.mass, c.damping_ratio),
            damping_from_ratio(c.angular_stiffness, h.inertia, c.angular_damping_ratio),
        )
        guide_k = s_g * self._per_axis(g.stiffness, g.angular_stiffness)
        resist_d = s_hap * self._per_axis(r.damping, r.angular_damping)

        b = DiagramBuilder()
        demux = b.AddSystem(Demultiplexer([n, n, n]))  # u_h, x_v, x_t_h
        pos = b.AddNamedSystem("handle_position", Integrator(n))
        vel = b.AddNamedSystem("handle_velocity", Integrator(n))
        # forces, one block per physical term (eq. 4.3 and 3.2.3)
        device = b.AddSystem(MatrixGain(-_diag(device_d)))  # friction on v_h
        center = b.AddSystem(MatrixGain(-_diag(center_k)))  # centering spring on x_h
        spring_h = b.AddSystem(MatrixGain(-_diag(coupling_k)))  # -k_c x_h
        spring_v = b.AddSystem(MatrixGain(_diag(coupling_k)))  # +k_c x_v
        damper = b.AddSystem(MatrixGain(-_diag(coupling_d)))  # coupling damping on v_h
        guide_h = b.AddSystem(MatrixGain(-_diag(guide_k)))  # -s_g k_g x_h
        guide_t = b.AddSystem(MatrixGain(_diag(guide_k)))  # +s_g k_g x_t_h
        resist = b.AddSystem(MatrixGain(-_diag(resist_d)))  # -s_hap d_res v_h
        total = b.AddSystem(Adder(9, n))
        inv_mass = b.AddSystem(MatrixGain(_diag(1.0 / mass)))
        for blk in (device, damper, resist):
            b.Connect(vel.get_output_port(), blk.get_input_port())
        for blk in (center, spring_h, guide_h):
            b.Connect(pos.get_output_port(), blk.get_input_port())
        b.Connect(demux.get_output_port(1), spring_v.get_input_port())
        b.Connect(demux.get_output_port(2), guide_t.get_input_port())
        terms = [demux.get_output_port(0)] + [
            blk.get_output_port() for blk in (device, center, spring_h, spring_v, damper, guide_h, guide_t, resist)
        ]
        for i, port in enumerate(terms):
            b.Connect(port, total.get_input_port(i))
        b.Connect(total.get_output_port(), inv_mass.get_input_port())
        b.Connect(inv_mass.get_output_port(), vel.get_input_port())
        b.Connect(vel.get_output_port(), pos.get_input_port())
        out = b.AddSystem(Multiplexer([n, n]))
        b.Connect(pos.get_output_port(), out.get_input_port(0))
        b.Connect(vel.get_output_port(), out.get_input_port(1))
        b.ExportInput(demux.get_input_port(), "handle_inputs")
        b.ExportOutput(out.get_output_port(), "handle_state")
        return b.Build(), (pos, vel)

    def _robot_diagram(self):
        """Continuous robot impedance: input x_cmd (n), output [x_r, v_r] (2n)."""
        from pydrake.all import Adder, DiagramBuilder, Integrator, MatrixGain, Multiplexer

        p, n = self.params, self.n
        r = p.robot
        mass = self._per_axis(r.mass, r.inertia)
        stiff = self._per_axis(r.stiffness, r.angular_stiffness)
        damp = self._per_axis(r.damping, r.angular_damping)
        b = DiagramBuilder()
        pos = b.AddNamedSystem("robot_position", Integrator(n))
        vel = b.AddNamedSystem("robot_velocity", Integrator(n))
        spring_x = b.AddSystem(MatrixGain(-_diag(stiff)))  # -K_r x_r
        spring_cmd = b.AddSystem(MatrixGain(_diag(stiff)))  # +K_r x_cmd
        damper = b.AddSystem(MatrixGain(-_diag(damp)))  # -D_r v_r
        total = b.AddSystem(Adder(3, n))
        inv_mass = b.AddSystem(MatrixGain(_diag(1.0 / mass)))
        b.Connect(pos.get_output_port(), spring_x.get_input_port())
        b.Connect(vel.get_output_port(), damper.get_input_port())
        for i, blk in enumerate((spring_x, spring_cmd, damper)):
            b.Connect(blk.get_output_port(), total.get_input_port(i))
        b.Connect(total.get_output_port(), inv_mass.get_input_port())
        b.Connect(inv_mass.get_output_port(), vel.get_input_port())
        b.Connect(vel.get_output_port(), pos.get_input_port())
        out = b.AddSystem(Multiplexer([n, n]))
        b.Connect(pos.get_output_port(), out.get_input_port(0))
        b.Connect(vel.get_output_port(), out.get_input_port(1))
        b.ExportInput(spring_cmd.get_input_port(), "robot_command")
        b.ExportOutput(out.get_output_port(), "robot_state")
        return b.Build(), (pos, vel)

    def _mapping_blocks(self, b):
        """Gains and offsets of the handle<->robot transform and of the target mapping."""
        from pydrake.all import Adder, ConstantVectorSource, MatrixGain

        n = self.n
        fwd = b.AddSystem(MatrixGain(_diag(self._scale) @ self._rot))  # s R x_h
        offset = b.AddSystem(ConstantVectorSource(self._offset))
        neg_offset = b.AddSystem(ConstantVectorSource(-self._offset))
        cmd = b.AddSystem(Adder(2, n))  # x_cmd = s R x_h + p
        b.Connect(fwd.get_output_port(), cmd.get_input_port(0))
        b.Connect(offset.get_output_port(), cmd.get_input_port(1))
        back_sum = b.AddSystem(Adder(2, n))  # x_r - p
        back = b.AddSystem(MatrixGain(_diag(1.0 / self._scale) @ self._rot.T))  # x_v
        b.Connect(neg_offset.get_output_port(), back_sum.get_input_port(1))
        b.Connect(back_sum.get_output_port(), back.get_input_port())
        tgt_sum = b.AddSystem(Adder(2, n))  # target - p
        tgt = b.AddSystem(MatrixGain(_diag(1.0 / self._scale) @ self._rot.T))  # x_t_h
        b.Connect(neg_offset.get_output_port(), tgt_sum.get_input_port(1))
        b.Connect(tgt_sum.get_output_port(), tgt.get_input_port())
        return fwd, cmd, back_sum, back, tgt_sum, tgt

    def _build(self, s_g: float, s_hap: float) -> None:
        from pydrake.all import (
            DiagramBuilder,
            DiscreteTimeApproximation,
            DiscreteTimeDelay,
            FirstOrderTaylorApproximation,
            Demultiplexer,
            Multiplexer,
        )

        n, d, dt = self.n, self.d, self.params.dt
        handle, handle_parts = self._handle_diagram(s_g, s_hap)
        robot, robot_parts = self._robot_diagram()
        b = DiagramBuilder()
        inputs = b.AddSystem(Demultiplexer([n, n]))  # [u_h, target]
        fwd, cmd, back_sum, back, tgt_sum, tgt = self._mapping_blocks(b)
        b.Connect(inputs.get_output_port(1), tgt_sum.get_input_port(0))
        hin = b.AddSystem(Multiplexer([n, n, n]))  # handle inputs [u_h, x_v, x_t_h]
        b.Connect(inputs.get_output_port(0), hin.get_input_port(0))
        b.Connect(back.get_output_port(), hin.get_input_port(1))
        b.Connect(tgt.get_output_port(), hin.get_input_port(2))
        hsplit = b.AddSystem(Demultiplexer([n, n]))
        rsplit = b.AddSystem(Demultiplexer([n, n]))

        if d == 0:
            h_sys = b.AddNamedSystem("handle", handle)
            r_sys = b.AddNamedSystem("robot", robot)
        else:
            h_sys = b.AddNamedSystem("handle", self._discretise(handle, 3 * n))
            r_sys = b.AddNamedSystem("robot", self._discretise(robot, n))
        b.Connect(hin.get_output_port(), h_sys.get_input_port(0))
        b.Connect(h_sys.get_output_port(0), hsplit.get_input_port())
        b.Connect(r_sys.get_output_port(0), rsplit.get_input_port())
        b.Connect(cmd.get_output_port(), r_sys.get_input_port(0))
        if d == 0:
            b.Connect(hsplit.get_output_port(0), fwd.get_input_port())
            b.Connect(rsplit.get_output_port(0), back_sum.get_input_port(0))
            delays = ()
        else:
            delay_h = b.AddNamedSystem("handle_channel", DiscreteTimeDelay(dt, d - 1, n))
            delay_r = b.AddNamedSystem("robot_channel", DiscreteTimeDelay(dt, d - 1, n))
            b.Connect(hsplit.get_output_port(0), delay_h.get_input_port())
            b.Connect(delay_h.get_output_port(), fwd.get_input_port())
            b.Connect(rsplit.get_output_port(0), delay_r.get_input_port())
            b.Connect(delay_r.get_output_port(), back_sum.get_input_port(0))
            delays = (delay_h, delay_r)
        b.ExportInput(inputs.get_input_port(), "u_and_target")
        diagram = b.Build()
        ctx = diagram.CreateDefaultContext()
        diagram.get_input_port(0).FixValue(ctx, np.zeros(2 * n))
        if d == 0:
            cont = FirstOrderTaylorApproximation(diagram, ctx)
            self.system = DiscreteTimeApproximation(cont, dt)
            self._context = self.system.CreateDefaultContext()
            perm = self._permutation_continuous(diagram, ctx, h_sys, r_sys, handle, robot, handle_parts, robot_parts)
            a, bb, f0 = self.system.A(), self.system.B(), self.system.f0()
        else:
            self.system = diagram
            self._context = ctx
            perm = self._permutation_discrete(diagram, ctx, h_sys, r_sys, delays)
            a, bb, f0 = self._probe_affine(diagram, ctx, 2 * n)
        # perm[i] = Drake index of our state i
        self._perm = np.asarray(perm)
        self.A = a[np.ix_(self._perm, self._perm)]
        self.B = bb[self._perm, :n]
        self.B_target = bb[self._perm, n:]
        self.c = f0[self._perm]

    def _probe_affine(self, diagram, ctx, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, f0) of the discrete diagram's update x+ = A x + B u + f0 in Drake's state order,
        by evaluating Drake's own discrete update at zero and at unit vectors (it is affine;
        FirstOrderTaylorApproximation does not accept diagrams of discretised systems)."""
        sizes = [ctx.get_discrete_state(g).size() for g in range(ctx.num_discrete_state_groups())]
        nx = sum(sizes)

        def update(x: np.ndarray, u: np.ndarray) -> np.ndarray:
            i = 0
            for g, size in enumerate(sizes):
                ctx.SetDiscreteState(g, x[i : i + size])
                i += size
            diagram.get_input_port(0).FixValue(ctx, u)
            values = diagram.EvalUniquePeriodicDiscreteUpdate(ctx)
            return np.concatenate([values.get_vector(g).CopyToVector() for g in range(len(sizes))])

        zx, zu = np.zeros(nx), np.zeros(n_in)
        f0 = update(zx, zu)
        a = np.column_stack([update(e, zu) - f0 for e in np.eye(nx)])
        b = np.column_stack([update(zx, e) - f0 for e in np.eye(n_in)])
        update(zx, zu)
        return a, b, f0

    def _discretise(self, continuous_diagram, n_in: int):
        from pydrake.all import DiscreteTimeApproximation, FirstOrderTaylorApproximation

        ctx = continuous_diagram.CreateDefaultContext()
        continuous_diagram.get_input_port(0).FixValue(ctx, np.zeros(n_in))
        lin = FirstOrderTaylorApproximation(continuous_diagram, ctx)
        return DiscreteTimeApproximation(lin, self.params.dt)

    # ---- state bookkeeping ----------------------------------------------------------------

    def _permutation_continuous(self, diagram, ctx, h_sys, r_sys, handle, robot, handle_parts, robot_parts):
        """Drake continuous-state index of each of our states (d = 0), found by marking each
        integrator's state in its own sub-context and reading the diagram's state vector."""
        n = self.n
        marks = {}
        value = 1.0
        for outer, inner, parts, names in (
            (h_sys, handle, handle_parts, ("handle_position", "handle_velocity")),
            (r_sys, robot, robot_parts, ("robot_position", "robot_velocity")),
        ):
            sub = diagram.GetMutableSubsystemContext(outer, ctx)
            for integ, name in zip(parts, names):
                ictx = inner.GetMutableSubsystemContext(integ, sub)
                vals = value + np.arange(n)
                ictx.SetContinuousState(vals)
                for i in range(n):
                    marks[vals[i]] = self.layout[name].start + i
                value += n
        full = ctx.get_continuous_state_vector().CopyToVector()
        perm = np.empty(self.layout.size, dtype=int)
        for drake_idx, v in enumerate(full):
            perm[marks[float(v)]] = drake_idx
        return perm

    def _permutation_discrete(self, diagram, ctx, h_sys, r_sys, delays):
        """Drake discrete-state index of each of our states (d >= 1)."""
        n, d = self.n, self.d
        marks = {}
        value = 1.0
        # the discretised handle/robot keep the continuous ordering [position, velocity]
        for sys_, names in ((h_sys, ("handle_position", "handle_velocity")), (r_sys, ("robot_position", "robot_velocity"))):
            sub = diagram.GetMutableSubsystemContext(sys_, ctx)
            vals = value + np.arange(2 * n)
            sub.SetDiscreteState(vals)
            for i in range(n):
                marks[vals[i]] = self.layout[names[0]].start + i
                marks[vals[n + i]] = self.layout[names[1]].start + i
            value += 2 * n
        for delay, name in zip(delays, ("handle_history", "robot_history")):
            sub = diagram.GetMutableSubsystemContext(delay, ctx)
            vals = value + np.arange(d * n)
            sub.SetDiscreteState(vals)
            for block in range(d):  # block 0 is the oldest sample: lag d
                lag = d - block
                for i in range(n):
                    marks[vals[block * n + i]] = self.layout.index(name, i, lag)
            value += d * n
        full = np.concatenate(
            [ctx.get_discrete_state(g).CopyToVector() for g in range(ctx.num_discrete_state_groups())]
        )
        perm = np.empty(self.layout.size, dtype=int)
        for drake_idx, v in enumerate(full):
            perm[marks[float(v)]] = drake_idx
        for sys_ in (h_sys, r_sys, *delays):  # back to zero initial state
            sub = diagram.GetMutableSubsystemContext(sys_, ctx)
            sub.SetDiscreteState(np.zeros(sub.get_discrete_state_vector().size()))
        return perm

    def _set_state(self, x: np.ndarray) -> None:
        full = np.empty(self.layout.size)
        full[self._perm] = x
        if self.d == 0:
            self._context.SetDiscreteState(full)
            return
        i = 0
        for g in range(self._context.num_discrete_state_groups()):
            size = self._context.get_discrete_state(g).size()
            self._context.SetDiscreteState(g, full[i : i + size])
            i += size

    def _get_state(self, values) -> np.ndarray:
        if self.d == 0:
            full = values.get_vector().CopyToVector()
        else:
            full = np.concatenate([values.get_vector(g).CopyToVector() for g in range(values.num_groups())])
        return full[self._perm]

    def step(self, x: np.ndarray, u: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
        """One step of the Drake system's own discrete update from our-layout state x."""
        tgt = self.theta[4:] if target is None else np.asarray(target, dtype=float)
        self._set_state(np.asarray(x, dtype=float))
        self.system.get_input_port(0).FixValue(self._context, np.concatenate([u, tgt]))
        return self._get_state(self.system.EvalUniquePeriodicDiscreteUpdate(self._context))

    def rollout(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        traj = np.empty((inputs.shape[0] + 1, self.layout.size))
        traj[0] = x0
        for k in range(inputs.shape[0]):
            traj[k + 1] = self.step(traj[k], inputs[k])
        return traj
