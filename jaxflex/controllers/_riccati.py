"""The continuous-time algebraic Riccati equation (CARE) of LQR, in pure JAX.

    A^T P + P A - P B R^{-1} B^T P + Q = 0,    K = R^{-1} B^T P

``solve_care`` returns the stabilising solution P (A - B K Hurwitz); ``lqr_gain`` returns K.
Both work under ``jit`` and ``vmap`` and are differentiable with respect to A, B, Q and R.

Forward solve, in four steps (n states, the Hamiltonian H = [[A, -G], [-Q, -A^T]] of order
2n, G = B R^{-1} B^T):

1. Symplectic balancing (Benner 1997, as ``scipy.linalg.solve_continuous_are``): Osborne's
   iteration on |H| in powers of 2, made symplectic, diag(D, D^{-1}). The manipulator's H
   spans ~7 orders of magnitude (modal stiffness ~1e6 per unit of modal mass next to the unit
   kinematic rows; more with tighter weights); balanced, the problem is that of the state
   z = D^{-1} x, with P = D^{-1} P_z D^{-1} (D from 2^-8 to 2^5 for the LQR's default weights).
2. The matrix sign function of H by Newton's iteration with determinant scaling, on the
   symmetric matrix J H (Byers 1987), so every iterate stays exactly symmetric.
3. P from the stable invariant subspace: (sign(H) + I) [I; P] = 0, by least squares.
4. Two Newton–Kleinman steps (each a Lyapunov equation), which take the sign function's
   result to the accuracy the problem's conditioning allows.

Derivative, by implicit differentiation (``jax.custom_jvp``; reverse mode by transposition):
with A_c = A - B K, the tangent dP solves the Lyapunov equation

    A_c^T dP + dP A_c + dA^T P + P dA - P dG P + dQ = 0,
    dG = dB R^{-1} B^T + B R^{-1} dB^T - B R^{-1} dR R^{-1} B^T,

solved in the balanced coordinates through its Kronecker form (an n^2 x n^2 linear system:
36 x 36 for the paper's 6 states). The forward iterations are never differentiated.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import fmt, is_concrete

# Osborne sweeps of the balancing: the manipulator's Hamiltonian reaches the fixed point in
# 2-3, so 8 leave a margin (and a balance short of the fixed point is still a fine scaling).
_BALANCE_SWEEPS = 8
# At most this many sign iterations; with determinant scaling ~10 are typical.
_SIGN_MAX_ITER = 100
_NEWTON_STEPS = 2


def _promote(*arrays: Any) -> tuple[jax.Array, ...]:
    dtype = jnp.result_type(*arrays, 1.0)
    return tuple(jnp.asarray(a, dtype=dtype) for a in arrays)


def _sym(X: jax.Array) -> jax.Array:
    return 0.5 * (X + X.T)


def _lu_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    # LU and triangular solves: lighter to compile than jnp.linalg.solve, and still linear
    # (transposable) in b, which is all the tangent rule needs.
    return jax.scipy.linalg.lu_solve(jax.scipy.linalg.lu_factor(a), b)


def _gram(B: jax.Array, R: jax.Array) -> jax.Array:
    """G = B R^{-1} B^T, symmetric."""
    return _sym(B @ _lu_solve(R, B.T))


def _hamiltonian(A: jax.Array, G: jax.Array, Q: jax.Array) -> jax.Array:
    return jnp.block([[A, -G], [-Q, -A.T]])


def _balance(A: jax.Array, G: jax.Array, Q: jax.Array) -> jax.Array:
    """The state scaling d (powers of 2, shape (n,)) of the symplectic balancing of H.

    Osborne's iteration equalises the 2-norms of row and column i of |H| off the diagonal;
    its scaling t = diag(t_x, t_lambda) is then made symplectic, d = sqrt(t_x / t_lambda)
    rounded to a power of 2, as ``scipy.linalg.solve_continuous_are(balanced=True)``.
    """
    n = A.shape[0]
    M = jnp.abs(_hamiltonian(A, G, Q))
    M = M * (1.0 - jnp.eye(2 * n, dtype=M.dtype))
    tiny = jnp.finfo(M.dtype).tiny

    index = jnp.arange(2 * n)

    def coordinate(i, carry):
        M, e = carry
        c = jnp.sqrt(jnp.sum(M[:, i] ** 2))
        r = jnp.sqrt(jnp.sum(M[i, :] ** 2))
        ok = (c > tiny) & (r > tiny)
        k = jnp.where(ok, jnp.round(0.5 * (jnp.log2(jnp.where(ok, r, 1.0)) - jnp.log2(jnp.where(ok, c, 1.0)))), 0.0)
        f = jnp.where(index == i, jnp.exp2(k), 1.0)  # column i times 2^k, row i over 2^k
        return M * f[None, :] / f[:, None], e + jnp.where(index == i, k, 0.0)

    def sweep(_, carry):
        return jax.lax.fori_loop(0, 2 * n, coordinate, carry)

    _, e = jax.lax.fori_loop(0, _BALANCE_SWEEPS, sweep, (M, jnp.zeros(2 * n, M.dtype)))
    return jnp.exp2(jnp.round(0.5 * (e[:n] - e[n:])))


def _lyap(Ac: jax.Array, E: jax.Array) -> jax.Array:
    """X with Ac^T X + X Ac + E = 0 (Kronecker form; row-major vec(M X N) = (M kron N^T) vec X)."""
    n = Ac.shape[0]
    eye = jnp.eye(n, dtype=Ac.dtype)
    L = jnp.kron(Ac.T, eye) + jnp.kron(eye, Ac.T)
    return _sym(_lu_solve(L, -E.reshape(n * n)).reshape(n, n))


def _residual(A: jax.Array, G: jax.Array, Q: jax.Array, P: jax.Array) -> jax.Array:
    return _sym(A.T @ P + P @ A - P @ G @ P + Q)


def _sign_iteration(Hs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(sign(Hs), converged) by the determinant-scaled Newton iteration on W = J Hs."""
    N = Hs.shape[0]
    n = N // 2
    eye_n = jnp.eye(n, dtype=Hs.dtype)
    zero = jnp.zeros((n, n), Hs.dtype)
    J = jnp.block([[zero, eye_n], [-eye_n, zero]])
    eps = jnp.finfo(Hs.dtype).eps
    tol = 10.0 * N * eps

    def cond(state):
        _, delta, k = state
        return (k < _SIGN_MAX_ITER) & (delta > tol)

    def body(state):
        W, delta, k = state
        lu, piv = jax.scipy.linalg.lu_factor(W)
        # |det Z| = |det(J^{-1} W)| = |det W|. Scaling speeds up the first iterations; near
        # convergence it would only slow the final quadratic steps down, so it stops there.
        logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu))))
        c = jnp.where(delta > 1e-2, jnp.exp(logdet / N), 1.0)
        W_new = _sym(0.5 * (W / c + c * (J @ jax.scipy.linalg.lu_solve((lu, piv), J))))
        delta = jnp.sum(jnp.abs(W_new - W)) / jnp.maximum(jnp.sum(jnp.abs(W_new)), jnp.finfo(Hs.dtype).tiny)
        return W_new, delta, k + 1

    W0 = _sym(J @ Hs)
    W, delta, _ = jax.lax.while_loop(cond, body, (W0, jnp.asarray(jnp.inf, Hs.dtype), jnp.asarray(0)))
    converged = delta <= jnp.sqrt(eps)
    return -J @ W, converged  # Z = J^{-1} W = -J W


@jax.jit
def _solve(A: jax.Array, B: jax.Array, Q: jax.Array, R: jax.Array) -> jax.Array:
    """The stabilising P (NaN where the sign iteration fails or P does not solve the CARE)."""
    n = A.shape[0]
    G = _gram(B, R)
    d = _balance(A, G, Q)
    inv_d = 1.0 / d
    As = A * inv_d[:, None] * d[None, :]  # D^{-1} A D
    Gs = G * inv_d[:, None] * inv_d[None, :]  # D^{-1} G D^{-1}
    Qs = Q * d[:, None] * d[None, :]  # D Q D
    Z, converged = _sign_iteration(_hamiltonian(As, Gs, Qs))
    eye = jnp.eye(n, dtype=A.dtype)
    lhs = jnp.concatenate([Z[:n, n:], Z[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([Z[:n, :n] + eye, Z[n:, :n]], axis=0)
    Ps = jnp.linalg.lstsq(lhs, rhs)[0]
    # The stable subspace is a graph [I; P] only when (A, B) is stabilisable; otherwise the
    # least-squares fit leaves a residual of order 1 (and Newton would still converge, to a
    # solution that is not stabilising).
    tiny = jnp.finfo(A.dtype).tiny
    graph = jnp.linalg.norm(lhs @ Ps - rhs) / jnp.maximum(jnp.linalg.norm(rhs), tiny)
    Ps = _sym(Ps)
    for _ in range(_NEWTON_STEPS):
        # Newton–Kleinman in increment form: (As - Gs Ps)^T dP + dP (As - Gs Ps) + Res(Ps) = 0.
        Ps = Ps + _lyap(As - Gs @ Ps, _residual(As, Gs, Qs, Ps))
    # And the relative residual of the balanced equation: that the iterations converged.
    scale = jnp.linalg.norm(Qs) + 2.0 * jnp.linalg.norm(As) * jnp.linalg.norm(Ps) + jnp.linalg.norm(Ps @ Gs @ Ps)
    res = jnp.linalg.norm(_residual(As, Gs, Qs, Ps)) / jnp.maximum(scale, tiny)
    tol = jnp.sqrt(jnp.finfo(A.dtype).eps)
    ok = converged & (graph <= tol) & (res <= tol) & jnp.all(jnp.isfinite(Ps))
    P = _sym(Ps * inv_d[:, None] * inv_d[None, :])
    return jnp.where(ok, P, jnp.nan)


@jax.custom_jvp
def _care(A: jax.Array, B: jax.Array, Q: jax.Array, R: jax.Array) -> jax.Array:
    return _solve(A, B, Q, R)


@_care.defjvp
def _care_jvp(primals, tangents):
    P = _care(*primals)  # through _care itself, so that higher derivatives also use this rule
    return P, _tangent(*primals, P, *tangents)


@jax.jit
def _tangent(A, B, Q, R, P, dA, dB, dQ, dR):
    G = _gram(B, R)
    d = jax.lax.stop_gradient(_balance(A, G, Q))
    Rinv_Bt = _lu_solve(R, B.T)  # (m, n)
    Ac = A - B @ (Rinv_Bt @ P)
    dB_Rinv_Bt = dB @ Rinv_Bt
    dG = dB_Rinv_Bt + dB_Rinv_Bt.T - Rinv_Bt.T @ dR @ Rinv_Bt
    E = dA.T @ P + P @ dA + dQ - P @ dG @ P
    dd = d[:, None] * d[None, :]
    dPs = _lyap(Ac * (1.0 / d)[:, None] * d[None, :], E * dd)  # balanced: D^{-1} Ac D and D E D
    return dPs / dd


def _check_args(A: Any, B: Any, Q: Any, R: Any) -> None:
    shapes = {name: np.shape(v) for name, v in (("A", A), ("B", B), ("Q", Q), ("R", R))}
    a = shapes["A"]
    if len(a) != 2 or a[0] != a[1] or a[0] < 1:
        raise ValueError(f"A must be a square matrix (n, n), got shape {a}")
    n = a[0]
    if len(shapes["B"]) != 2 or shapes["B"][0] != n or shapes["B"][1] < 1:
        raise ValueError(f"B must have shape ({n}, m) for A of shape {a}, got shape {shapes['B']}")
    m = shapes["B"][1]
    for name, size in (("Q", n), ("R", m)):
        if shapes[name] != (size, size):
            raise ValueError(f"{name} must have shape {(size, size)} for A {a} and B {shapes['B']}, got {shapes[name]}")
    if not is_concrete(A, B, Q, R):
        return
    for name, v in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise ValueError(f"{name} must be finite, got {fmt(v)}")
    for name, v in (("Q", Q), ("R", R)):
        v = np.asarray(v, dtype=float)
        if np.max(np.abs(v - v.T), initial=0.0) > 1e-10 * np.max(np.abs(v), initial=0.0):
            raise ValueError(f"{name} must be symmetric, got {fmt(v)}")
    q_min = np.min(np.linalg.eigvalsh(np.asarray(Q, dtype=float)))
    if q_min < -1e-12 * max(np.max(np.abs(np.asarray(Q, dtype=float))), 1e-300):
        raise ValueError(f"Q must be positive semi-definite, its smallest eigenvalue is {q_min:.6g}")
    r_min = np.min(np.linalg.eigvalsh(np.asarray(R, dtype=float)))
    if not r_min > 0:
        raise ValueError(f"R must be positive definite, its smallest eigenvalue is {r_min:.6g}")


def solve_care(A: Any, B: Any, Q: Any, R: Any) -> jax.Array:
    r"""The stabilising solution P of A^T P + P A - P B R^{-1} B^T P + Q = 0.

    Args:
        A: state matrix, shape (n, n).
        B: input matrix, shape (n, m).
        Q: state weight, symmetric positive semi-definite, shape (n, n).
        R: input weight, symmetric positive definite, shape (m, m).

    Returns:
        P, symmetric, shape (n, n), with A - B R^{-1} B^T P Hurwitz. Pure JAX: works under
        ``jit`` and ``vmap`` and is differentiable in all four arguments (implicit
        differentiation; see the module's docstring). Under tracing, a problem with no
        stabilising solution gives NaN.

    Raises:
        ValueError: for shapes that do not fit; with concrete values also for non-finite
            entries, Q or R not symmetric, Q not positive semi-definite, R not positive
            definite, and when there is no stabilising solution ((A, B) not stabilisable, or
            (Q, A) with an unobservable mode on the imaginary axis).

    Example:
        >>> P = solve_care(model.A, model.B, jnp.diag(q), jnp.diag(r))
    """
    _check_args(A, B, Q, R)
    A, B, Q, R = _promote(A, B, Q, R)
    P = _care(A, B, _sym(Q), _sym(R))
    if is_concrete(P):
        _check_solution(A, B, R, P)
    return P


def _check_solution(A: jax.Array, B: jax.Array, R: jax.Array, P: jax.Array) -> None:
    P = np.asarray(P)
    if np.all(np.isfinite(P)):
        K = np.linalg.solve(np.asarray(R), np.asarray(B).T @ P)
        poles = np.linalg.eigvals(np.asarray(A) - np.asarray(B) @ K)
        if np.max(poles.real) < 0:
            return
    raise ValueError(
        "the Riccati equation has no stabilising solution: check that (A, B) is stabilisable (every "
        "unstable mode of A reachable from the inputs) and that Q observes every mode of A on the "
        f"imaginary axis; eigenvalues of A: {fmt(np.linalg.eigvals(np.asarray(A)))}"
    )


def lqr_gain(A: Any, B: Any, Q: Any, R: Any) -> jax.Array:
    """The LQR gain K = R^{-1} B^T P (u = -K x minimises the integral of x^T Q x + u^T R u).

    Same arguments, checks and transformations as ``solve_care``; returns shape (m, n).
    """
    P = solve_care(A, B, Q, R)
    _, B, _, R = _promote(A, B, Q, R)
    return jnp.linalg.solve(_sym(R), B.T @ P)
