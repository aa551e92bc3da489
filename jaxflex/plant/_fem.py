"""Euler–Bernoulli finite-element beam, clamped at the hub and free at the tip (paper §2.1).

Hermite cubic elements with two nodal degrees of freedom (w, w'). The element mass
matrix carries the element length l in its prefactor, rho*S*l/420 (README, Model note 3).
The generalised symmetric eigenproblem K v = omega^2 M v is solved in its inverse form
(M v = omega^-2 K v) in a basis of stiffness-normalised element deformations, where K is
the identity (``stiffness_basis``), with ``eigh``, so that gradients flow to the
parameters. Round-off in omega_1 is that of the working precision (about 1e-7 relative in
float32, 1e-13 in float64), whatever the number of elements.

Modes are normalised so that  int_0^L phi_i(r)^2 dr = L  (dimensionless shapes, the
classical cantilever normalisation, for which |phi_i(L)| = 2) with phi_i(L) > 0.
The sign convention matters beyond plots: it keeps the modal bases of a nominal
and a perturbed beam aligned, which Monte Carlo relies on (README, Model note 9).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Two- and three-point Gauss–Legendre rules on [0, 1].
_G2_X = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
_G2_W = np.array([0.5, 0.5])
_G3_X = np.array([0.5 - 0.5 * np.sqrt(0.6), 0.5, 0.5 + 0.5 * np.sqrt(0.6)])
_G3_W = np.array([5.0, 8.0, 5.0]) / 18.0


def element_mass(rho_s: jax.Array, l: jax.Array) -> jax.Array:
    """Consistent element mass matrix  rho*S*l/420 * [...]  (README, Model note 3)."""
    m = jnp.array(
        [
            [156.0, 22.0 * l, 54.0, -13.0 * l],
            [22.0 * l, 4.0 * l**2, 13.0 * l, -3.0 * l**2],
            [54.0, 13.0 * l, 156.0, -22.0 * l],
            [-13.0 * l, -3.0 * l**2, -22.0 * l, 4.0 * l**2],
        ]
    )
    return rho_s * l / 420.0 * m


def element_stiffness(ei: jax.Array, l: jax.Array) -> jax.Array:
    """Element bending stiffness matrix  E*I/l^3 * [...]  (paper §2.1)."""
    k = jnp.array(
        [
            [12.0, 6.0 * l, -12.0, 6.0 * l],
            [6.0 * l, 4.0 * l**2, -6.0 * l, 2.0 * l**2],
            [-12.0, -6.0 * l, 12.0, -6.0 * l],
            [6.0 * l, 2.0 * l**2, -6.0 * l, 4.0 * l**2],
        ]
    )
    return ei / l**3 * k


def hermite(xi: jax.Array, l: jax.Array, derivative: int) -> jax.Array:
    """Hermite shape functions (or their r-derivatives) at local xi in [0, 1]; shape (..., 4)."""
    # Divisions by l are written as products with 1/l: XLA may or may not rewrite
    # x / broadcast(l) into x * broadcast(1/l) depending on the surrounding program (it
    # differs between a 1-device and a sharded one), which would change the last bit.
    inv_l = 1.0 / l
    if derivative == 0:
        n = [1 - 3 * xi**2 + 2 * xi**3, l * (xi - 2 * xi**2 + xi**3), 3 * xi**2 - 2 * xi**3, l * (xi**3 - xi**2)]
    elif derivative == 1:
        n = [(6 * xi**2 - 6 * xi) * inv_l, 1 - 4 * xi + 3 * xi**2, (6 * xi - 6 * xi**2) * inv_l, 3 * xi**2 - 2 * xi]
    elif derivative == 2:
        inv_l2 = inv_l * inv_l
        n = [(12 * xi - 6) * inv_l2, (6 * xi - 4) * inv_l, (6 - 12 * xi) * inv_l2, (6 * xi - 2) * inv_l]
    else:
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative}")
    return jnp.stack(n, axis=-1)


def assemble(n_elements: int, rho_s: jax.Array, ei: jax.Array, length: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Global mass and stiffness matrices with the hub node clamped; shape (2n, 2n) each."""
    l = length / n_elements
    me, ke = element_mass(rho_s, l), element_stiffness(ei, l)
    n_dof = 2 * (n_elements + 1)
    dofs = 2 * np.arange(n_elements)[:, None] + np.arange(4)[None, :]
    rows, cols = dofs[:, :, None], dofs[:, None, :]
    shape = (n_elements, 4, 4)
    m = jnp.zeros((n_dof, n_dof), me.dtype).at[rows, cols].add(jnp.broadcast_to(me, shape))
    k = jnp.zeros((n_dof, n_dof), ke.dtype).at[rows, cols].add(jnp.broadcast_to(ke, shape))
    return m[2:, 2:], k[2:, 2:]


def stiffness_basis(n_elements: int, ei: jax.Array, length: jax.Array, dtype) -> jax.Array:
    """Nodal dofs of unit, stiffness-normalised element deformations; shape (2n, 2n).

    Each element's strain energy depends only on its deformation relative to the rigid
    motion of its left node, (delta, dtheta) = (w_b - w_a - l w'_a, w'_b - w'_a), through
    the 2x2 block EI/l^3 [[12, -6l], [-6l, 4l^2]] = G G^T. With the deformations written as
    (delta, dtheta)_e = G^-T y_e, column 2e + k of the returned P holds the clamped-free
    beam's nodal dofs when y_e[k] = 1 and every other y vanishes, so that  P^T K P = I
    exactly: the nodal values are sums (integrals) of the element deformations, and no
    ill-conditioned matrix is ever factorised or inverted.
    """
    l = length / n_elements
    inv_l = 1.0 / l
    inv_s = jnp.sqrt(l**3 * (1.0 / ei))  # 1 / sqrt(EI / l^3)
    node, elem = np.arange(n_elements)[:, None], np.arange(n_elements)[None, :]
    after = jnp.asarray(elem <= node, dtype)  # element j deforms node e's dofs when j <= e
    lever = jnp.asarray(np.where(elem < node, node - elem, 0), dtype)  # w_e moves by (e - j) l dtheta_j
    w_y1 = after * (inv_s / (2.0 * np.sqrt(3.0)))
    w_y2 = after * (0.5 * inv_s) + lever * inv_s
    t_y1 = jnp.zeros_like(after)
    t_y2 = after * (inv_l * inv_s)
    blocks = jnp.stack([jnp.stack([w_y1, w_y2], axis=-1), jnp.stack([t_y1, t_y2], axis=-1)], axis=1)
    return blocks.reshape(2 * n_elements, 2 * n_elements)


def clamped_free_modes(
    n_elements: int, n_modes: int, rho_s: jax.Array, ei: jax.Array, length: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Lowest ``n_modes`` clamped-free modes.

    Returns ``(omega, nodal, m_red, k_red, k_modal)``: angular frequencies [rad/s], the
    nodal vectors of the normalised shapes including the clamped hub dofs (shape
    (2*(n_elements+1), n_modes)), the reduced global matrices, and the modal stiffness
    E I int(phi_i'' phi_j'') computed from the element deformations (v^T K v would lose
    its digits to cancellation, the nodal K spanning ~10 orders of magnitude).
    """
    m_red, k_red = assemble(n_elements, rho_s, ei, length)
    # Solve the inverse problem  M v = mu K v,  mu = 1 / omega^2, in the stiffness-normalised
    # basis v = P y (P^T K P = I): S = P^T M P is a well-scaled dense matrix whose largest
    # eigenvalues are the lowest modes, resolved to the working precision's round-off
    # (float32 included), whatever the number of elements.
    p = stiffness_basis(n_elements, ei, length, m_red.dtype)
    s = p.T @ m_red @ p
    mu, u = jnp.linalg.eigh(0.5 * (s + s.T))
    mu, u = mu[::-1][:n_modes], u[:, ::-1][:, :n_modes]
    v = p @ u
    # Normalise to int(phi^2) = L, i.e. v^T M v = rho S L, with the tip displacement positive.
    scale = jnp.sqrt(rho_s * length / jnp.einsum("im,ij,jm->m", v, m_red, v))
    scale = scale * jnp.where(v[-2, :] < 0, -1.0, 1.0)
    v = v * scale[None, :]
    y = u * scale[None, :]  # the modes' element deformations: E I int(phi'' phi'') = y^T y
    k_modal = y.T @ y
    nodal = jnp.concatenate([jnp.zeros((2, n_modes), v.dtype), v], axis=0)
    omega = 1.0 / jnp.sqrt(mu)
    return omega, nodal, m_red, k_red, k_modal


def element_dofs(nodal: jax.Array, element: jax.Array) -> jax.Array:
    """Nodal values (w, w', w, w') of each mode on the given elements; shape (..., 4, n_modes)."""
    idx = 2 * element[..., None] + jnp.arange(4).reshape((1,) * element.ndim + (4,))
    return nodal[idx]


def evaluate(nodal: jax.Array, length: jax.Array, r: jax.Array, derivative: int = 0) -> jax.Array:
    """phi_i^(derivative)(r) for every mode; r of any shape, result (*r.shape, n_modes)."""
    n_elements = nodal.shape[0] // 2 - 1
    l = length / n_elements
    r = jnp.asarray(r, dtype=nodal.dtype)
    r_l = r * (1.0 / l)  # a product, not a division: see hermite
    element = jnp.clip(jnp.floor(r_l), 0, n_elements - 1).astype(jnp.int32)
    xi = r_l - element
    n = hermite(xi, l, derivative)  # (..., 4)
    return jnp.einsum("...k,...km->...m", n, element_dofs(nodal, element))


def _element_points(n_elements, l, lo, hi, x_rule):
    """Quadrature points (local xi) and lengths of the intervals [lo_e, hi_e] per element."""
    e = jnp.arange(n_elements)
    a = e * l
    lo_e = jnp.clip(lo, a, a + l)
    hi_e = jnp.clip(hi, a, a + l)
    width = hi_e - lo_e  # 0 for elements outside [lo, hi]
    x_rule = jnp.asarray(x_rule, dtype=width.dtype)
    r = lo_e[:, None] + width[:, None] * x_rule[None, :]
    xi = (r - a[:, None]) * (1.0 / l)  # a product, not a division: see hermite
    return e, xi, width


def integrate_curvature(nodal: jax.Array, length: jax.Array, lo: jax.Array, hi: jax.Array):
    """int_lo^hi phi_i'' dx (shape (n_modes,)) and int_lo^hi phi_i'' phi_j'' dx ((n, n)).

    phi'' is linear inside an element, so a two-point Gauss rule on each element's
    overlap with [lo, hi] is exact; clipping keeps both integrals differentiable in
    lo and hi (the patch positions).
    """
    n_elements = nodal.shape[0] // 2 - 1
    l = length / n_elements
    e, xi, width = _element_points(n_elements, l, lo, hi, _G2_X)
    d2 = jnp.einsum("epk,ekm->epm", hermite(xi, l, 2), element_dofs(nodal, e))  # (ne, 2, n)
    w = width[:, None] * jnp.asarray(_G2_W, dtype=width.dtype)[None, :]  # (ne, 2)
    first = jnp.einsum("ep,epm->m", w, d2)
    second = jnp.einsum("ep,epm,epn->mn", w, d2, d2)
    return first, second


def integrate_moment(nodal: jax.Array, length: jax.Array) -> jax.Array:
    """int_0^L phi_i(r) r dr for every mode (exact: a cubic times r with three Gauss points)."""
    n_elements = nodal.shape[0] // 2 - 1
    l = length / n_elements
    e, xi, width = _element_points(n_elements, l, jnp.zeros_like(length), length, _G3_X)
    phi = jnp.einsum("epk,ekm->epm", hermite(xi, l, 0), element_dofs(nodal, e))
    r = (e[:, None] + xi) * l
    w = width[:, None] * jnp.asarray(_G3_W, dtype=width.dtype)[None, :]
    return jnp.einsum("ep,ep,epm->m", w, r, phi)
