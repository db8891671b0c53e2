"""Independent NumPy (float64) reference of the closed loop in SPEC.md.

This module is deliberately written from SPEC.md only (sections 1-5 and 8) and
does not import torch or anything from ``cfc_torch``.  It is meant to be compared
with the library on identical noise to float64 round-off, so the discretisation
is exactly the reference scheme of SPEC section 4:

    for k = 0 .. steps:
        1. x_d, xd_dot, kb_i, kbdot_i at t_k = k*dt
        2. for i = 1..n (in sequence): (i >= 2) zeta_{i,1} from w_i and alpha_{i-1};
           z_i, xi_i, K_i, X_i, S_i, alpha_i (v for i = n)
        3. u = D(v)
        4. (k < steps) explicit Euler for the controller states and Euler-Maruyama
           for the plant, all derivatives evaluated at s_k.

State layout of s_k (one row per path), n = 3:
    x_1..x_n | w_2..w_n | zeta_{2,2}..zeta_{n,2} | r_1..r_n | theta_hat_1..theta_hat_n

Paper equation numbers are quoted as "eq. N"; errata as "SPEC E<k>".
"""
from __future__ import annotations

import math

import numpy as np

N_RULES = 7                                             # SPEC 3.2, N = 7
CENTRES = np.arange(1, N_RULES + 1, dtype=np.float64) - 4.0   # mu_l centred at l-4: -3..3
FAIL_ABS = 1e6                                          # |state| above this fails a path


# ----------------------------------------------------------------------------------
# Presets (SPEC section 5, tables I-III)
# ----------------------------------------------------------------------------------
class Example:
    """Everything the simulator knows about one paper example.

    Functions of x take x of shape (paths, n); functions of t take a float and
    return length-n arrays (or floats for the reference)."""

    def __init__(self, n, drift, diffusion, xd, xd_dot, kc, kb, kb_dot,
                 dead_zone, x0, theta0, r0):
        self.n = n
        self.drift = drift            # F(x, u): (paths, n)           eq. 1 drift
        self.diffusion = diffusion    # G(x):    (paths, n, r)        eq. 1 h_i^T
        self.xd, self.xd_dot = xd, xd_dot
        self.kc = kc                  # physical constraints |x_i| < kc_i(t)
        self.kb, self.kb_dot = kb, kb_dot   # barrier design bounds on xi_i
        self.dead_zone = dead_zone    # dict c_r, c_l, m_r, m_l (eqs. 2-4)
        self.x0 = np.asarray(x0, dtype=np.float64)
        self.theta0 = np.asarray(theta0, dtype=np.float64)
        self.r0 = np.asarray(r0, dtype=np.float64)


def _ex1_drift(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Example 1 drift x_{i+1} + f_i + d_i (u + f_n + d_n for i = n), table I, SPEC E1."""
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    f = (0.2 * (x2 + x3), 0.1 * np.cos((x1 + x3) * x2), x2 * x3)
    d = (np.cos(x2), np.sin(x1 * x3), np.sin(x2) * np.cos(x1))
    return np.stack([x2 + f[0] + d[0],
                     x3 + f[1] + d[1],
                     u + f[2] + d[2]], axis=1)


def _ex1_diffusion(x: np.ndarray) -> np.ndarray:
    """Example 1 h_i (r = 1, one shared Wiener process): (paths, 3, 1)."""
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    h = np.stack([0.3 * (0.2 + np.sin(x1)),
                  0.3 * x1 * x2,
                  0.1 * (1.0 + np.cos(x3))], axis=1)
    return h[:, :, None]


def _ex2_drift(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Example 2 (manipulator + DC motor, eqs. 70-72) drift."""
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    return np.stack([x2 + 0.2 * np.sin(x1 * x2 * x3),
                     x3 - 2.0 * np.sin(x1) - x2 + 0.2 * np.cos(x2 * x3),
                     -2.0 * x2 - x3 + x3 * np.cos(x1 * x2) + u], axis=1)


def _ex2_diffusion(x: np.ndarray) -> np.ndarray:
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    h = np.stack([0.15 * np.cos(x1),
                  np.sin(0.4 * x1 * x2),
                  0.1 * np.sin(x3)], axis=1)
    return h[:, :, None]


def get_example(example: int) -> Example:
    """SPEC section 5 presets."""
    if example == 1:
        return Example(
            n=3, drift=_ex1_drift, diffusion=_ex1_diffusion,
            xd=lambda t: 0.4 * math.sin(t),
            xd_dot=lambda t: 0.4 * math.cos(t),
            kc=lambda t: np.array([4.0 + 0.3 * math.sin(0.22 * t),
                                   4.0 + math.sin(t),
                                   6.5 + 2.0 * math.sin(2.0 * t)]),
            kb=lambda t: np.array([3.4 + 0.2 * math.sin(t),
                                   3.9 + 0.9 * math.sin(t),
                                   6.5 + math.sin(2.0 * t)]),
            kb_dot=lambda t: np.array([0.2 * math.cos(t),
                                       0.9 * math.cos(t),
                                       2.0 * math.cos(2.0 * t)]),
            dead_zone=dict(c_r=0.4, c_l=-1.9, m_r=1.0, m_l=1.2),
            x0=[0.01, 0.01, 0.01], theta0=[0.25, 1.1, 0.5], r0=[0.1, 0.1, 0.1])
    if example == 2:
        return Example(
            n=3, drift=_ex2_drift, diffusion=_ex2_diffusion,
            xd=lambda t: math.sin(0.2 * t) + 0.2 * math.sin(t),
            xd_dot=lambda t: 0.2 * math.cos(0.2 * t) + 0.2 * math.cos(t),
            kc=lambda t: np.array([2.0 + 0.1 * math.sin(t),
                                   2.5 + math.sin(t),
                                   2.0 + 2.0 * math.sin(2.0 * t)]),
            kb=lambda t: np.array([1.6 - 0.1 * math.sin(t),
                                   1.5 + 0.5 * math.sin(t),
                                   2.0 + math.sin(2.0 * t)]),
            kb_dot=lambda t: np.array([-0.1 * math.cos(t),
                                       0.5 * math.cos(t),
                                       2.0 * math.cos(2.0 * t)]),
            dead_zone=dict(c_r=1.0, c_l=-3.0, m_r=1.5, m_l=2.0),
            x0=[0.0, 0.1, 0.1], theta0=[0.25, 1.1, 0.5], r0=[0.1, 1.0, 0.1])
    raise ValueError(f"example must be 1 or 2, got {example!r}")


def paper_gains(example: int) -> dict:
    """Tables II / III gains (SPEC 5, E7: tables' k_i are c_i, h_i is zeta)."""
    if example == 1:
        return dict(c=[5.7] * 3, a=[2.0] * 3, gamma=[1.0] * 3, sigma=[0.1] * 3,
                    zeta=20.0, zeta_m=None)
    if example == 2:
        return dict(c=[5.0] * 3, a=[7.0] * 3, gamma=[1.0] * 3, sigma=[1.0, 1.2, 1.4],
                    zeta=25.0, zeta_m=None)
    raise ValueError(f"example must be 1 or 2, got {example!r}")


def default_zeta_m(zeta: float) -> float:
    """SPEC 3.5: Levant lambda_1 = 1.5 L^(1/2), lambda_0 = 1.1 L  ->  zeta_m = 1.1 (zeta/1.5)^2."""
    return 1.1 * (zeta / 1.5) ** 2


# ----------------------------------------------------------------------------------
# Building blocks (one per concept)
# ----------------------------------------------------------------------------------
def dead_zone(v: np.ndarray, c_r: float, c_l: float, m_r: float, m_l: float) -> np.ndarray:
    """Dead-zone input u = D(v), eqs. 2-4 (SPEC 2)."""
    return np.where(v >= c_r, m_r * (v - c_r),
                    np.where(v <= c_l, m_l * (v - c_l), 0.0))


def fuzzy_phi(X: np.ndarray) -> np.ndarray:
    """phi_l(X), l = 1..7 (eq. 74): the softmax over the 7 rules of the log-memberships
    sum_j log mu_l(X_j), mu_l(s) = exp(-(s - (l-4))^2 / 2) (stable where the plain quotient
    would be 0/0).  X: (paths, 4) -> (paths, 7)."""
    logm = -0.5 * np.sum((X[:, :, None] - CENTRES[None, None, :]) ** 2, axis=1)  # (paths, 7)
    logm = logm - np.max(logm, axis=1, keepdims=True)
    e = np.exp(logm)
    return e / np.sum(e, axis=1, keepdims=True)


def fuzzy_basis(X: np.ndarray) -> np.ndarray:
    """S = Phi^T Phi = sum_l phi_l(X)^2 (Lemma 3, eqs. 73-74, SPEC 3.2, E2).  X: (paths, 4)."""
    phi = fuzzy_phi(X)
    return np.sum(phi * phi, axis=1)


def barrier(kb_i: float, xi_i: np.ndarray) -> np.ndarray:
    """K_i = kb_i^4 - xi_i^4 (SPEC 3.1); the law is defined only where K_i > 0."""
    return kb_i ** 4 - xi_i ** 4


def filter_zeta1(w_i: np.ndarray, alpha_prev: np.ndarray, zeta2_i: np.ndarray,
                 zeta: float) -> np.ndarray:
    """zeta_{i,1} = -zeta |w_i - alpha_{i-1}|^(1/2) sign(w_i - alpha_{i-1}) + zeta_{i,2}  (eq. 13)."""
    e = w_i - alpha_prev
    return -zeta * np.sqrt(np.abs(e)) * np.sign(e) + zeta2_i


def filter_rates(zeta1_i: np.ndarray, zeta2_i: np.ndarray, zeta_m: float):
    """(w_i-dot, zeta_{i,2}-dot) of the Levant filter (eq. 13)."""
    return zeta1_i, -zeta_m * np.sign(zeta2_i - zeta1_i)


def law_common(c_i, a_i, theta_i, z_i, xi_i, K_i, S_i, B_i):
    """Terms shared by alpha_1, alpha_i and v (eqs. 25, 39, 53), SPEC E4 (K^(-1/3)):
    -c z - theta xi^3 S / (2 a^2 K) - (3/4) xi K^(-1/3) + B."""
    return (-c_i * z_i
            - theta_i * xi_i ** 3 * S_i / (2.0 * a_i ** 2 * K_i)
            - 0.75 * xi_i * np.power(K_i, -1.0 / 3.0)
            + B_i)


def theta_rate(gamma_i, a_i, sigma_i, theta_i, xi_i, K_i, S_i):
    """d theta_hat_i / dt = gamma xi^6 S / (2 a^2 K^2) - sigma theta_hat (eqs. 27, 41, 55; E5)."""
    return gamma_i * xi_i ** 6 * S_i / (2.0 * a_i ** 2 * K_i ** 2) - sigma_i * theta_i


def r_rates(r: np.ndarray, w_next: np.ndarray, alpha: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Compensating signals (eqs. 26, 40, 54):
    r_i-dot = (w_{i+1} - alpha_i + r_{i+1}) - c_i r_i (i < n),   r_n-dot = -c_n r_n.
    r, alpha: (paths, n); w_next: (paths, n-1) holds w_2..w_n."""
    rd = -c[None, :] * r
    rd[:, :-1] += w_next - alpha[:, :-1] + r[:, 1:]
    return rd


def unpack(s: np.ndarray, n: int):
    """Split the state rows into (x, w_2..n, zeta2_2..n, r, theta) views (a variant's
    state, if any, follows in s[:, 5n-2:], see variant_state)."""
    x = s[:, 0:n]
    w = s[:, n:2 * n - 1]
    z2 = s[:, 2 * n - 1:3 * n - 2]
    r = s[:, 3 * n - 2:4 * n - 2]
    th = s[:, 4 * n - 2:5 * n - 2]
    return x, w, z2, r, th


# ----------------------------------------------------------------------------------
# Controller variants (docs/model.md, "Controller variants"): each adds a term to
# alpha_i and has a state of its own, stored after theta_hat.
#   integral-action:      eta (1):    alpha_1 -= U tanh(eta / U),  eta' = k_I xi_1 K_1 / kb_1^4
#   weight-vector:        W_i (7 per channel): the norm term of alpha_i is replaced by
#                         -W_i . phi(X_i),  W_i' = Gamma_i (xi_i^3 phi(X_i) / K_i - sigma_i W_i),
#                         theta_hat held
#   disturbance-observer: p_i (1 per channel): d_i = p_i + ell_i x_i; the norm term of alpha_i
#                         is replaced by -d_i (+ w_i-dot for i >= 2), p_i' = -ell_i (d_i + b_i),
#                         b_i = x_{i+1} (i < n), m_hat v (i = n); p_i(0) = -ell_i x_i(0); theta_hat held
# ----------------------------------------------------------------------------------
def variant_rows(variant: dict | None, n: int) -> int:
    if variant is None:
        return 0
    return {"integral-action": 1, "weight-vector": n * N_RULES, "disturbance-observer": n}[variant["name"]]


def variant_state(s: np.ndarray, n: int) -> np.ndarray:
    return s[:, 5 * n - 2:]


def controller(t: float, s: np.ndarray, ex: Example, g: dict, kb_rate_sign: float,
               m_hat: float, variant: dict | None = None) -> dict:
    """SPEC 4 steps 1-3 at (t_k, s_k) for all paths.  Returns the control, the
    diagnostic signals and the time derivatives of the controller states."""
    n = ex.n
    x, w, z2, r, th = unpack(s, n)
    eta = variant_state(s, n)
    vname = None if variant is None else variant["name"]
    replaces = vname in ("weight-vector", "disturbance-observer")
    c, a, gam, sig = g["c"], g["a"], g["gamma"], g["sigma"]
    zeta, zeta_m = g["zeta"], g["zeta_m"]
    P = s.shape[0]

    # step 1: reference and barrier bounds at t_k
    xd, xdd = ex.xd(t), ex.xd_dot(t)
    kb, kbd = ex.kb(t), ex.kb_dot(t)

    W = np.empty((P, n))        # w_1 = x_d, w_2..w_n filter outputs   (eq. 14)
    Wd = np.empty((P, n))       # w_1-dot = x_d-dot, w_i-dot = zeta_{i,1}
    W[:, 0] = xd
    W[:, 1:] = w
    Wd[:, 0] = xdd
    xi = np.empty((P, n)); K = np.empty((P, n)); S = np.empty((P, n))
    alpha = np.empty((P, n))    # alpha_1..alpha_{n-1}; column n-1 holds the bracket of v
    z1 = np.empty((P, n - 1))   # zeta_{i,1}, i = 2..n
    PHI = np.empty((P, n, N_RULES))

    # step 2: channels in sequence (X_i needs w_i-dot = zeta_{i,1}, which needs alpha_{i-1})
    for i in range(n):
        if i >= 1:
            z1[:, i - 1] = filter_zeta1(w[:, i - 1], alpha[:, i - 1], z2[:, i - 1], zeta)
            Wd[:, i] = z1[:, i - 1]
        z_i = x[:, i] - W[:, i]                        # eq. 14
        xi[:, i] = z_i - r[:, i]                       # eq. 14
        K[:, i] = barrier(kb[i], xi[:, i])
        X_i = np.stack([x[:, i], W[:, i], Wd[:, i], xi[:, i]], axis=1)   # SPEC 3.2
        S[:, i] = fuzzy_basis(X_i)
        PHI[:, i] = fuzzy_phi(X_i)
        B_i = kb_rate_sign * xi[:, i] * kbd[i] / kb[i]                   # SPEC E3
        base = law_common(c[i], a[i], 0.0 if replaces else th[:, i], z_i, xi[:, i], K[:, i], S[:, i], B_i)
        if i == 0:
            alpha[:, 0] = base + xdd                                     # eq. 25
        else:
            alpha[:, i] = base - 0.25 * xi[:, i] * K[:, i]               # eqs. 39 / 53
        if vname == "integral-action" and i == 0:
            U = variant["limit"]
            alpha[:, 0] -= U * np.tanh(eta[:, 0] / U)
        elif vname == "weight-vector":
            alpha[:, i] -= np.sum(eta[:, i * N_RULES:(i + 1) * N_RULES] * PHI[:, i], axis=1)
        elif vname == "disturbance-observer":
            alpha[:, i] -= eta[:, i] + variant["ell"][i] * x[:, i]
            if i >= 1:
                alpha[:, i] += Wd[:, i]
    v = alpha[:, n - 1] / m_hat                                          # eq. 53, E5
    # step 3
    u = dead_zone(v, **ex.dead_zone)

    # rates of the controller states, all at s_k
    wdot, z2dot = filter_rates(z1, z2, zeta_m)                           # eq. 13
    rdot = r_rates(r, w, alpha, c)                                       # eqs. 26, 40, 54
    thdot = np.zeros_like(th) if replaces else theta_rate(gam[None, :], a[None, :], sig[None, :], th, xi, K, S)
    etadot = np.zeros_like(eta)
    if vname == "integral-action":
        etadot[:, 0] = variant["k_I"] * xi[:, 0] * K[:, 0] / kb[0] ** 4
    elif vname == "weight-vector":
        for i in range(n):
            Wi = eta[:, i * N_RULES:(i + 1) * N_RULES]
            etadot[:, i * N_RULES:(i + 1) * N_RULES] = variant["Gamma"][i] * (
                (xi[:, i] ** 3 / K[:, i])[:, None] * PHI[:, i] - sig[i] * Wi)
    elif vname == "disturbance-observer":
        b = np.concatenate([x[:, 1:], (m_hat * v)[:, None]], axis=1)
        for i in range(n):
            d_i = eta[:, i] + variant["ell"][i] * x[:, i]
            etadot[:, i] = -variant["ell"][i] * (d_i + b[:, i])

    return dict(xi=xi, K=K, S=S, v=v, u=u, W=W, wdot=wdot, z2dot=z2dot,
                rdot=rdot, thdot=thdot, etadot=etadot)


def euler_step(s: np.ndarray, ctl: dict, ex: Example, dt: float, dW: np.ndarray) -> np.ndarray:
    """SPEC 4 step 4: explicit Euler / Euler-Maruyama with derivatives at s_k."""
    n = ex.n
    x = s[:, :n]
    F = ex.drift(x, ctl["u"])
    G = ex.diffusion(x)                                   # (paths, n, r)
    ds = np.concatenate([F, ctl["wdot"], ctl["z2dot"], ctl["rdot"], ctl["thdot"], ctl["etadot"]], axis=1)
    s_new = s + ds * dt
    s_new[:, :n] += np.einsum("pnr,pr->pn", G, dW)
    return s_new


def initial_state(ex: Example, paths: int, variant: dict | None = None) -> np.ndarray:
    n = ex.n
    eta0 = np.zeros(variant_rows(variant, n))
    if variant is not None and variant["name"] == "disturbance-observer":
        eta0 = -np.asarray(variant["ell"], dtype=np.float64) * ex.x0      # d_hat(0) = 0
    row = np.concatenate([ex.x0, np.zeros(n - 1), np.zeros(n - 1), ex.r0, ex.theta0, eta0])
    return np.tile(row, (paths, 1))


def _prepare_gains(gains: dict, n: int) -> dict:
    g = {k: np.asarray(gains[k], dtype=np.float64).reshape(n) for k in ("c", "a", "gamma", "sigma")}
    g["zeta"] = float(gains["zeta"])
    zm = gains.get("zeta_m", None)
    g["zeta_m"] = default_zeta_m(g["zeta"]) if zm is None else float(zm)
    return g


# ----------------------------------------------------------------------------------
# The simulation loop with the failure / violation bookkeeping
# ----------------------------------------------------------------------------------
def simulate_numpy(example: int, gains: dict, eps: np.ndarray, dt: float, *,
                   kb_rate_sign: float = +1.0, m_hat: float = 1.0, variant: dict | None = None,
                   kb: tuple | None = None) -> dict:
    """Run the reference scheme on noise eps (steps, paths, r); dW_k = sqrt(dt) eps[k].

    variant: None (the paper's structure) or {"name": ..., settings and parameters}, e.g.
    {"name": "integral-action", "limit": 5.0, "k_I": 2.0} (see "Controller variants" above).
    kb: None (the example's barrier bounds) or (offset, amplitude, omega) with
    kb_i(t) = offset_i + amplitude_i sin(omega_i t), one sine per channel.

    Failure: a not-yet-failed path fails at t_k if some K_i <= 0, some state entry
    is non-finite or exceeds 1e6 in absolute value, or v is non-finite; from then on
    s_{k+1} = s_k and its recorded v_k = u_k = 0.  An alive path whose Euler
    candidate s_{k+1} is non-finite fails at t_{k+1} and keeps s_k.
    Violation: first k with |x_i,k| >= kc_i(t_k) for some i, or the failure index.
    """
    ex = get_example(example)
    if kb is not None:
        off, amp, om = (np.asarray(v, dtype=np.float64) for v in kb)
        ex.kb = lambda t: off + amp * np.sin(om * t)
        ex.kb_dot = lambda t: amp * om * np.cos(om * t)
    n = ex.n
    eps = np.asarray(eps, dtype=np.float64)
    steps, P, _r = eps.shape
    g = _prepare_gains(gains, n)
    sqdt = math.sqrt(dt)

    t = np.arange(steps + 1, dtype=np.float64) * dt
    rec = {k: np.zeros((steps + 1, P, n)) for k in ("x", "xi", "r", "theta", "w")}
    rec["eta"] = np.zeros((steps + 1, P, variant_rows(variant, n)))
    rec["v"] = np.zeros((steps + 1, P))
    rec["u"] = np.zeros((steps + 1, P))
    failed = np.zeros(P, dtype=bool)
    t_failed = np.full(P, np.inf)
    violated = np.zeros(P, dtype=bool)
    t_violated = np.full(P, np.inf)

    s = initial_state(ex, P, variant)
    with np.errstate(all="ignore"):
        for k in range(steps + 1):
            tk = t[k]
            ctl = controller(tk, s, ex, g, kb_rate_sign, m_hat, variant)

            # failure at t_k
            bad = (np.any(ctl["K"] <= 0.0, axis=1)
                   | np.any(~np.isfinite(s) | (np.abs(s) > FAIL_ABS), axis=1)
                   | ~np.isfinite(ctl["v"]))
            new_fail = bad & ~failed
            failed |= new_fail
            t_failed[new_fail] = tk

            # violation at t_k (constraint or failure, whichever first)
            x = s[:, :n]
            hit = np.any(np.abs(x) >= ex.kc(tk)[None, :], axis=1) | failed
            new_vio = hit & ~violated
            violated |= new_vio
            t_violated[new_vio] = tk

            # record index k
            _, w, _, r, th = unpack(s, n)
            rec["x"][k] = x
            rec["xi"][k] = ctl["xi"]
            rec["r"][k] = r
            rec["theta"][k] = th
            rec["eta"][k] = variant_state(s, n)
            rec["w"][k, :, 0] = ctl["W"][:, 0]
            rec["w"][k, :, 1:] = w
            rec["v"][k] = np.where(failed, 0.0, ctl["v"])
            rec["u"][k] = np.where(failed, 0.0, ctl["u"])

            if k == steps:
                break
            # step 4 (alive paths only; failed paths stay frozen)
            cand = euler_step(s, ctl, ex, dt, sqdt * eps[k])
            nonfinite = ~np.all(np.isfinite(cand), axis=1) & ~failed
            failed |= nonfinite
            t_failed[nonfinite] = t[k + 1]
            keep = failed                                   # frozen paths keep s_k
            s = np.where(keep[:, None], s, cand)

    return dict(t=t, x=rec["x"], xi=rec["xi"], r=rec["r"], theta=rec["theta"], w=rec["w"],
                v=rec["v"], u=rec["u"], eta=rec["eta"], failed=failed, t_failed=t_failed,
                violated=violated, t_violated=t_violated)


# ----------------------------------------------------------------------------------
# Self-check
# ----------------------------------------------------------------------------------
def _summary(out: dict, label: str) -> None:
    steps = out["t"].shape[0] - 1
    e = out["x"][:, :, 0] - out["w"][:, :, 0]
    late = e[steps // 2:]
    rms_late = float(np.sqrt(np.mean(late ** 2)))
    print(f"[{label}] T = {out['t'][-1]:.3f} s, paths = {e.shape[1]}: "
          f"rms_e_late = {rms_late:.4f}, rms_e = {float(np.sqrt(np.mean(e ** 2))):.4f}, "
          f"max|x3| = {float(np.max(np.abs(out['x'][:, :, 2]))):.3f}, "
          f"violating = {int(out['violated'].sum())}/{e.shape[1]}, "
          f"failed = {int(out['failed'].sum())}")
    if out["violated"].any():
        tv = out["t_violated"][out["violated"]]
        print(f"    violation times: min {tv.min():.3f}, max {tv.max():.3f}")


if __name__ == "__main__":
    import sys
    import time

    dt = 1e-3
    gains = paper_gains(1)
    eps = np.random.default_rng(0).standard_normal((3000, 8, 1))
    t0 = time.perf_counter()
    out = simulate_numpy(1, gains, eps, dt)
    print(f"numpy 3000 steps x 8 paths: {time.perf_counter() - t0:.2f} s")
    _summary(out, "ex1 paper gains, 3 s")

    try:
        import torch
        from torchsde_loop import simulate_torchsde
    except ImportError as exc:          # torchsde not installed: skip the comparison
        print("torchsde comparison skipped:", exc)
    else:
        for nst in (200, 3000):
            sub = eps[:nst]
            ref = simulate_numpy(1, gains, sub, dt)
            if ref["failed"].any():
                print(f"{nst} steps: failures present, comparison skipped")
                continue
            yT = simulate_torchsde(1, gains, n_paths=8, t_final=nst * dt, dt=dt, seed=None,
                                   eps=torch.from_numpy(sub))
            xT = yT[:, :3].numpy()
            full_ref = np.concatenate([ref["x"][-1], ref["w"][-1, :, 1:]], axis=1)
            print(f"torchsde vs numpy, {nst} steps: max |dx_T| = "
                  f"{np.max(np.abs(xT - ref['x'][-1])):.3e}, "
                  f"max |d(x,w)_T| = {np.max(np.abs(yT[:, :5].numpy() - full_ref)):.3e}")

    if "--long" in sys.argv:
        steps = 30000
        eps = np.random.default_rng(1).standard_normal((steps, 16, 1))
        t0 = time.perf_counter()
        out = simulate_numpy(1, gains, eps, dt)
        print(f"numpy 30000 steps x 16 paths: {time.perf_counter() - t0:.1f} s")
        _summary(out, "ex1 paper gains, 30 s")
        eps2 = np.random.default_rng(2).standard_normal((3000, 16, 1))
        out2 = simulate_numpy(2, paper_gains(2), eps2, dt)
        _summary(out2, "ex2 paper gains, 3 s")
        if out2["failed"].any():
            print(f"    ex2 failure times: {np.sort(out2['t_failed'][out2['failed']])}")
