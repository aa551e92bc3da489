"""Modal model of the manipulator with PZT actuators (paper §2.1–2.3, README, Model notes 3–9).

Generalised coordinates q = [theta, a_1, ..., a_n], inputs u = [u_m, u_p^1, ..., u_p^p].

    M q'' + H q' + (K + Kp) q = f u

    M  = [[J_m + rho S L^3/3,  rho S int(phi_j r)],
          [rho S int(phi_i r), rho S int(phi_i phi_j)]]          (item 4: no extra r)
    K  = blockdiag(0, E I int(phi_i'' phi_j''))                 (item 5: the square)
    Kp = blockdiag(0, sum_n E_c W_c t_c t_b^2 / 4 int_patch(phi_i'' phi_j''))   (item 6)
    H  = diag(B_m, 2 xi_i m_ii omega_i)
    f  = [[k_m, 0], [0, f_p]],  f_p[i, n] = -sgn(z_c) d31 E_c W_c t_b / 2 int_patch(Xi_c phi_i'')

State x = [q, q'];  x' = A x + B u,  y = C x  with  y = [L theta, phi_1(L) a_1, ...].
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_bool, check_numeric, check_shape, fmt, is_concrete, tracing
from . import _fem
from ._params import LinkParams

#: Largest number of beam elements (40 resolve omega_1 to 3e-9 already).
MAX_ELEMENTS = 400


#: Most flexible modes a model keeps (a truth plant for spillover; the design model keeps 2).
MAX_MODES = 12


def min_elements(n_modes: int) -> int:
    """Fewest beam elements for ``n_modes`` modes: max(4, 2 n) up to 4 modes, 4 n beyond (mode n has
    about n / 2 wavelengths: four elements per mode keep omega_n within 0.1 % of a fine mesh)."""
    return max(4, 2 * n_modes) if n_modes <= 4 else 4 * n_modes


def check_sizes(n_elements: int, n_modes: int) -> None:
    """Raise ``ValueError`` unless 1 <= n_modes <= MAX_MODES and min_elements(n_modes) <= n_elements <= MAX_ELEMENTS."""
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or not 1 <= n_modes <= MAX_MODES:
        raise ValueError(f"n_modes must be an integer from 1 to {MAX_MODES}, got {n_modes!r}")
    low = min_elements(n_modes)
    if (
        not isinstance(n_elements, (int, np.integer))
        or isinstance(n_elements, bool)
        or not low <= n_elements <= MAX_ELEMENTS
    ):
        raise ValueError(
            f"n_elements must be an integer from {low} to {MAX_ELEMENTS} (for n_modes={n_modes}), got {n_elements!r}"
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Model:
    """The linear modal model of the link; every field is an array leaf.

    Attributes:
        omega: clamped-free angular frequencies [rad/s], shape (n_modes,).
        phi_tip: phi_i(L) [-], shape (n_modes,) (|phi_i(L)| = 2 with int phi^2 = L).
        M: mass matrix, (1+n_modes)^2 [kg m^2, kg m, kg].
        K: beam stiffness (no PZT), (1+n_modes)^2 [N/m on the modal block].
        Kp: PZT passive stiffness, (1+n_modes)^2.
        H: viscous damping, (1+n_modes)^2.
        f: input matrix (1+n_modes, 1+n_patches): k_m at [0, 0] [N m/V], PZT forces [N/V].
        A, B, C: state space, x = [theta, a, theta', a'], y = [L theta, phi_i(L) a_i].
        nodal: nodal vectors of the mode shapes (with the clamped hub dofs).
        length: beam length L [m].
    """

    omega: jax.Array
    phi_tip: jax.Array
    M: jax.Array
    K: jax.Array
    Kp: jax.Array
    H: jax.Array
    f: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    nodal: jax.Array
    length: jax.Array

    @property
    def n_modes(self) -> int:
        return int(self.omega.shape[-1])

    @property
    def n_inputs(self) -> int:
        return int(self.f.shape[-1])

    @property
    def n_outputs(self) -> int:
        return int(self.C.shape[-2])

    @property
    def n_states(self) -> int:
        return int(self.A.shape[-1])

    def mode_shape(self, r: jax.Array, derivative: int = 0) -> jax.Array:
        """phi_i(r), phi_i'(r) or phi_i''(r) (derivative 0, 1, 2); shape (*r.shape, n_modes).

        ``r`` in metres from the hub, 0 <= r <= L. Units: phi is dimensionless,
        phi' in 1/m, phi'' in 1/m^2.
        """
        return _fem.evaluate(self.nodal, self.length, r, derivative)

    def tip_displacement(self, x: jax.Array) -> jax.Array:
        """Total tip displacement d(L) = L theta + sum_i phi_i(L) a_i [m] of state(s) x."""
        n = 1 + self.n_modes
        return jnp.asarray(x)[..., :n] @ self.C.sum(axis=0)[:n]


def build_model(
    params: LinkParams,
    n_elements: int = 40,
    n_modes: int = 2,
    *,
    pzt_cross_stiffness: bool = True,
) -> Model:
    """Build the modal model of the paper from physical parameters.

    Args:
        params: physical parameters (``LinkParams.paper()`` for the default preset).
        n_elements: number of Hermite beam elements, from max(4, 2 * n_modes) to
            ``jaxflex.plant.MAX_ELEMENTS`` = 400 (default 40).
        n_modes: number of flexible modes kept, 1 to ``MAX_MODES`` = 12 (default 2, the paper's
            choice; ``LinkParams.xi`` needs one damping ratio per mode: ``truth_model`` extends it).
        pzt_cross_stiffness: full PZT stiffness matrix (default). ``False`` keeps only its
            diagonal, the paper's orthogonality assumption (README, Model note 6).

    Returns:
        A ``Model``. Pure JAX: works under ``jit`` (``n_elements``, ``n_modes`` and the flag
        are static), ``vmap`` over a batch of ``params`` and ``grad`` with respect to them.

    Example:
        >>> model = build_model(LinkParams.paper())
        >>> model.omega  # rad/s, about [84.86, 531.83]
    """
    check_sizes(n_elements, n_modes)
    check_bool("pzt_cross_stiffness", pzt_cross_stiffness)
    if not isinstance(params, LinkParams):
        raise TypeError(f"params must be a LinkParams, got {type(params).__name__}")
    for field in dataclasses.fields(params):  # (a string or a bool array would pass the shape checks)
        check_numeric(f"LinkParams.{field.name}", getattr(params, field.name))
    check_shape("LinkParams.xi", params.xi, (n_modes,))
    n_p = np.shape(params.r_s)[-1] if np.ndim(params.r_s) == 1 else None
    if n_p is None:
        raise ValueError(
            f"LinkParams.r_s must be a 1-D array of patch starts, got shape {np.shape(params.r_s)} "
            "(vmap over a batch of parameter sets instead of passing the batch)"
        )
    for name in ("L", "rho", "E", "S", "I", "J_m", "B_m", "k_m"):
        check_shape(f"LinkParams.{name}", getattr(params, name), ())
    params.validate()
    dtype = jnp.result_type(params.rho)
    # The FEM eigenproblem is solved in a stiffness-normalised basis (_fem), accurate to the
    # working precision's round-off, float32 included (x64 off: omega_1 to ~1e-6 relative).
    # Whenever float64 is available the model is still computed in it and cast back to
    # ``dtype``: the decoupling gains downstream span ~15 orders of magnitude.
    work = jnp.float64 if jax.config.jax_enable_x64 else dtype
    model = _build(params.astype(work), n_elements, n_modes, bool(pzt_cross_stiffness))
    if work != dtype:
        model = jax.tree_util.tree_map(lambda a: a.astype(dtype), model)
    _check_finite_model(model, params)
    return model


def _check_finite_model(model: Model, params: LinkParams) -> None:
    """Raise ``ValueError`` if the built matrices are not finite (concrete values only): parameters
    that each pass ``LinkParams.validate`` can still make a singular or overflowing FEM problem
    (rho = 1e-300 kg/m^3: a mass matrix of subnormal numbers), which would end in NaN trajectories
    or in an eigensolver's error naming none of them."""
    fields = ("M", "K", "Kp", "H", "f", "omega", "A", "B")
    if not is_concrete(model) or tracing():
        return
    bad = [name for name in fields if not np.all(np.isfinite(np.asarray(getattr(model, name))))]
    if bad:
        named = ", ".join(f"{name} = {fmt(getattr(params, name))}" for name in ("rho", "S", "E", "I", "L", "J_m"))
        raise ValueError(
            f"build_model: the model's {', '.join(bad)} hold non-finite values: the parameters make a singular or "
            f"overflowing mass or stiffness matrix (mass per length rho S = {fmt(params.rho * params.S)} kg/m, "
            f"stiffness E I = {fmt(params.E * params.I)} N m^2; LinkParams {named}): use physical magnitudes"
        )


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _build(p: LinkParams, n_elements: int, n_modes: int, pzt_cross_stiffness: bool) -> Model:
    # One compiled program per (n_elements, n_modes, flag): called eagerly, its ~150 operations
    # would each be compiled and dispatched on their own (~6 s per build on a 2-core CPU).
    dtype = jnp.result_type(p.rho)
    rho_s = p.rho * p.S
    ei = p.E * p.I
    omega, nodal, m_red, _, k_modal = _fem.clamped_free_modes(n_elements, n_modes, rho_s, ei, p.L)
    v = nodal[2:]
    m_modal = v.T @ m_red @ v  # rho S int(phi_i phi_j) — diagonal up to round-off
    # k_modal = E I int(phi_i'' phi_j''), from the modes' element deformations (_fem)
    moment = rho_s * _fem.integrate_moment(nodal, p.L)  # rho S int(phi_i r)

    # PZT patches: curvature integrals over each patch (vmapped over patches).
    first, second = jax.vmap(_fem.integrate_curvature, in_axes=(None, None, 0, 0))(nodal, p.L, p.r_s, p.r_e)
    kp_coef = p.E_c * p.W_c * p.t_c * p.t_b**2 / 4.0  # (n_patches,)
    kp_modal = jnp.einsum("p,pij->ij", kp_coef, second)
    if not pzt_cross_stiffness:
        kp_modal = jnp.diag(jnp.diag(kp_modal))
    fp_coef = -p.sgn_zc * p.d31 * p.E_c * p.W_c * p.t_b / 2.0 * p.Xi_c  # (n_patches,)
    f_p = first.T * fp_coef[None, :]  # (n_modes, n_patches)

    n = 1 + n_modes
    M = jnp.zeros((n, n), dtype)
    M = M.at[0, 0].set(p.J_m + rho_s * p.L**3 / 3.0)
    M = M.at[0, 1:].set(moment).at[1:, 0].set(moment)
    M = M.at[1:, 1:].set(0.5 * (m_modal + m_modal.T))
    K = jnp.zeros((n, n), dtype).at[1:, 1:].set(0.5 * (k_modal + k_modal.T))
    Kp = jnp.zeros((n, n), dtype).at[1:, 1:].set(kp_modal)
    damping = jnp.concatenate([p.B_m[None], 2.0 * p.xi * jnp.diag(m_modal) * omega])
    H = jnp.diag(damping)
    n_patches = p.r_s.shape[-1]
    f = jnp.zeros((n, 1 + n_patches), dtype).at[0, 0].set(p.k_m).at[1:, 1:].set(f_p)

    phi_tip = nodal[-2, :]
    m_inv_k = jnp.linalg.solve(M, K + Kp)
    m_inv_h = jnp.linalg.solve(M, H)
    m_inv_f = jnp.linalg.solve(M, f)
    eye, zero = jnp.eye(n, dtype=dtype), jnp.zeros((n, n), dtype)
    A = jnp.block([[zero, eye], [-m_inv_k, -m_inv_h]])
    B = jnp.concatenate([jnp.zeros((n, 1 + n_patches), dtype), m_inv_f], axis=0)
    C = jnp.zeros((n, 2 * n), dtype).at[0, 0].set(p.L)
    C = C.at[jnp.arange(1, n), jnp.arange(1, n)].set(phi_tip)
    return Model(omega=omega, phi_tip=phi_tip, M=M, K=K, Kp=Kp, H=H, f=f, A=A, B=B, C=C, nodal=nodal, length=p.L)


def truth_model(params: LinkParams, n_modes: int = 4, n_elements: int | None = None, **kwargs) -> Model:
    """A higher-fidelity plant of the same rig: ``build_model`` with ``n_modes`` modes (default 4),
    ``params.xi`` extended with its last ratio for the modes it does not name, and enough elements
    (default ``max(40, min_elements(n_modes))``). Its first modes equal the design model's (same mesh):
    ``jaxflex.truncate(truth, 2)`` is ``build_model(params)``. Works under ``vmap`` over ``params``."""
    if n_elements is None:
        n_elements = max(40, min_elements(n_modes)) if isinstance(n_modes, (int, np.integer)) else 40
    check_sizes(n_elements, n_modes)
    xi = jnp.asarray(params.xi)
    have = int(xi.shape[-1])
    if have > n_modes:
        xi = xi[..., :n_modes]
    elif have < n_modes:
        xi = jnp.concatenate([xi, jnp.broadcast_to(xi[..., -1:], (*xi.shape[:-1], n_modes - have))], axis=-1)
    return build_model(params.replace(xi=xi), n_elements, n_modes, **kwargs)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MotorElectrics:
    """A voltage-driven DC motor: L di/dt = u_m - R i - k_b theta', torque k_t i (README, Model notes 21).

    The paper's model is current-driven, torque = k_m u_m (``build_model``'s, the default everywhere).
    ``with_motor(model, motor)`` adds the armature current as a state of a truth plant.

    Attributes:
        R: armature resistance [Ohm] (> 0).
        L: armature inductance [H] (> 0).
        k_t: torque constant [N m/A] (> 0).
        k_b: back-EMF constant [V s/rad] (>= 0).
    """

    R: jax.Array
    L: jax.Array
    k_t: jax.Array
    k_b: jax.Array

    @classmethod
    def create(cls, R: float = 1.0, L: float = 1e-3, k_t: float = 1.0, k_b: float = 0.0) -> MotorElectrics:
        """A motor whose torque per volt at rest is k_t / R (1 N m/V by default, the paper's k_m) and whose
        electrical pole is at R / L (1000 rad/s by default); k_b = 0: no back-EMF."""
        for name, v in (("R", R), ("L", L), ("k_t", k_t), ("k_b", k_b)):
            check_numeric(f"MotorElectrics.{name}", v)
        motor = cls(*(jnp.asarray(v, dtype=float) for v in (R, L, k_t, k_b)))
        motor.validate()
        return motor

    def validate(self) -> None:
        if not is_concrete(self):
            return
        for name in ("R", "L", "k_t"):
            v = float(np.asarray(getattr(self, name)))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MotorElectrics.{name} must be finite and > 0, got {fmt(v)}")
        kb = float(np.asarray(self.k_b))
        if not (np.isfinite(kb) and kb >= 0):
            raise ValueError(f"MotorElectrics.k_b must be finite and >= 0 [V s/rad], got {fmt(kb)}")


def with_motor(model: Model, motor: MotorElectrics) -> Model:
    """``model`` driven through ``motor``: the state [theta, a, theta', a', i] with the armature current i [A],

        x' = A x + B_p u_p + (B_m / k_m) k_t i,    L i' = u_m - R i - k_b theta',

    B_m, B_p the motor's and the PZTs' columns of B and k_m = f[0, 0] (the torque the paper's model puts
    out per volt). A truth plant for the sampled loop only: a controller reads it through sensors (or the
    first modes' coordinates), never its current. The modal matrices (M, K, f, ...) are the model's."""
    if model.A.shape[-1] != 2 * (1 + model.n_modes):
        raise ValueError("with_motor: the model has motor electrics already")
    motor.validate()
    n_x = model.n_states
    dtype = jnp.result_type(model.A)
    k_m = model.f[0, 0]
    torque_per_amp = model.B[:, 0] / k_m * motor.k_t  # (n_x,)
    A = jnp.zeros((n_x + 1, n_x + 1), dtype)
    A = A.at[:n_x, :n_x].set(model.A).at[:n_x, n_x].set(torque_per_amp)
    A = A.at[n_x, 1 + model.n_modes].set(-motor.k_b / motor.L).at[n_x, n_x].set(-motor.R / motor.L)
    B = jnp.zeros((n_x + 1, model.n_inputs), dtype).at[:n_x, 1:].set(model.B[:, 1:]).at[n_x, 0].set(1.0 / motor.L)
    C = jnp.concatenate([model.C, jnp.zeros((model.C.shape[0], 1), dtype)], axis=1)
    return dataclasses.replace(model, A=A.astype(dtype), B=B.astype(dtype), C=C)


def has_motor(model: Model) -> bool:
    """Whether ``model`` carries the armature current as a state (``with_motor``)."""
    return int(model.A.shape[-1]) == 2 * (1 + model.n_modes) + 1


def motor_of(model: Model) -> MotorElectrics | None:
    """The ``MotorElectrics`` a ``with_motor`` plant was built with (None for a current-driven model)."""
    if not has_motor(model):
        return None
    n_x = 2 * (1 + model.n_modes)
    n_q = n_x // 2
    inv_L = model.B[n_x, 0]
    L = 1.0 / inv_L
    per_volt = jnp.linalg.solve(model.M, model.f[:, 0])[0] / model.f[0, 0]  # theta'' per N m / k_m
    k_t = model.A[n_q, n_x] / per_volt
    return MotorElectrics(R=-model.A[n_x, n_x] * L, L=L, k_t=k_t, k_b=-model.A[n_x, n_q] * L)
