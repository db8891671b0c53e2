"""The SPEC.md closed loop written as a ``torchsde`` SDE (a baseline for throughput
and a cross-check of the NumPy reference in ``numpy_loop.py``).

The extended state y (paths, 5n-2) = x | w_2..w_n | zeta_{2,2}..zeta_{n,2} | r | theta_hat
is one Ito SDE with noise_type="general":
    dy = f(t, y) dt + g(t, y) dW,   g = [h(x); 0]   (controller states get no diffusion).
f evaluates the whole controller (SPEC 3, 4 steps 1-3) at (t, y), so torchsde's
``method="euler"`` (Euler-Maruyama, drift and diffusion at the left end of each step)
is exactly the reference scheme of SPEC 4 with a zero-order hold on u.

NOT included: the failure handling of the reference (freezing paths whose barrier
K_i <= 0 or whose state blows up).  A crossed barrier gives NaN in that path only
(rows are independent), which then stays NaN.  No constraint/violation bookkeeping.

This file does not import cfc_torch.  The fixed-noise mode (``eps=``) feeds the same
standard normals as ``numpy_loop.simulate_numpy`` through ``GridBrownian``.
"""
from __future__ import annotations

import math
import time
from typing import Optional

import torch
import torchsde
from torchsde._brownian.brownian_base import BaseBrownian   # interface sdeint expects

from numpy_loop import default_zeta_m, get_example, paper_gains  # plain-float presets

CENTRES = torch.arange(1, 8, dtype=torch.float64) - 4.0          # SPEC 3.2 rule centres


# ----------------------------------------------------------------------------------
# Plant, in torch (same formulas as numpy_loop; SPEC 5)
# ----------------------------------------------------------------------------------
def plant_drift(example: int, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    if example == 1:    # x_{i+1} + f_i + d_i, table I, SPEC E1
        return torch.stack([x2 + 0.2 * (x2 + x3) + torch.cos(x2),
                            x3 + 0.1 * torch.cos((x1 + x3) * x2) + torch.sin(x1 * x3),
                            u + x2 * x3 + torch.sin(x2) * torch.cos(x1)], dim=1)
    return torch.stack([x2 + 0.2 * torch.sin(x1 * x2 * x3),                 # eqs. 70-72
                        x3 - 2.0 * torch.sin(x1) - x2 + 0.2 * torch.cos(x2 * x3),
                        -2.0 * x2 - x3 + x3 * torch.cos(x1 * x2) + u], dim=1)


def plant_diffusion(example: int, x: torch.Tensor) -> torch.Tensor:
    """h(x): (paths, 3, 1), r = 1."""
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    if example == 1:
        h = torch.stack([0.3 * (0.2 + torch.sin(x1)), 0.3 * x1 * x2,
                         0.1 * (1.0 + torch.cos(x3))], dim=1)
    else:
        h = torch.stack([0.15 * torch.cos(x1), torch.sin(0.4 * x1 * x2),
                         0.1 * torch.sin(x3)], dim=1)
    return h.unsqueeze(-1)


def _bounds(example: int, t: torch.Tensor):
    """x_d, x_d-dot, kb (3,), kb-dot (3,) at t (0-dim tensor)."""
    s, c, s2, c2 = torch.sin(t), torch.cos(t), torch.sin(2 * t), torch.cos(2 * t)
    if example == 1:
        xd, xdd = 0.4 * s, 0.4 * c
        kb = torch.stack([3.4 + 0.2 * s, 3.9 + 0.9 * s, 6.5 + s2])
        kbd = torch.stack([0.2 * c, 0.9 * c, 2.0 * c2])
    else:
        xd = torch.sin(0.2 * t) + 0.2 * s
        xdd = 0.2 * torch.cos(0.2 * t) + 0.2 * c
        kb = torch.stack([1.6 - 0.1 * s, 1.5 + 0.5 * s, 2.0 + s2])
        kbd = torch.stack([-0.1 * c, 0.5 * c, 2.0 * c2])
    return xd, xdd, kb, kbd


def _dead_zone(v, c_r, c_l, m_r, m_l):
    """eqs. 2-4."""
    zero = torch.zeros_like(v)
    return torch.where(v >= c_r, m_r * (v - c_r), torch.where(v <= c_l, m_l * (v - c_l), zero))


def _fuzzy_S(X: torch.Tensor) -> torch.Tensor:
    """S = sum_l phi_l^2, phi = softmax of the log-memberships (SPEC 3.2)."""
    logm = -0.5 * ((X.unsqueeze(-1) - CENTRES.to(X)) ** 2).sum(dim=1)
    phi = torch.softmax(logm, dim=1)
    return (phi * phi).sum(dim=1)


# ----------------------------------------------------------------------------------
# The SDE
# ----------------------------------------------------------------------------------
class ClosedLoopSDE(torch.nn.Module):
    noise_type = "general"
    sde_type = "ito"

    def __init__(self, example: int, gains: dict, *, kb_rate_sign: float = 1.0,
                 m_hat: float = 1.0, dtype=torch.float64):
        super().__init__()
        self.example = example
        self.n = 3
        self.dz = get_example(example).dead_zone
        f = lambda k: torch.as_tensor(gains[k], dtype=dtype).reshape(3)
        self.c, self.a, self.gam, self.sig = f("c"), f("a"), f("gamma"), f("sigma")
        self.zeta = float(gains["zeta"])
        zm = gains.get("zeta_m", None)
        self.zeta_m = default_zeta_m(self.zeta) if zm is None else float(zm)
        self.kb_rate_sign = float(kb_rate_sign)
        self.m_hat = float(m_hat)

    def f(self, t, y):
        """Drift of the extended state: plant drift with u = D(v(t, y)) and the
        controller rates (eqs. 13, 25-27, 39-41, 53-55)."""
        n = self.n
        x, w, z2 = y[:, 0:3], y[:, 3:5], y[:, 5:7]
        r, th = y[:, 7:10], y[:, 10:13]
        t = torch.as_tensor(t, dtype=y.dtype)
        xd, xdd, kb, kbd = _bounds(self.example, t)
        alpha, xis, Ks, Ss, z1s = [], [], [], [], []
        for i in range(n):
            if i == 0:
                W_i, Wd_i = xd.expand_as(x[:, 0]), xdd.expand_as(x[:, 0])
            else:
                e = w[:, i - 1] - alpha[i - 1]
                Wd_i = -self.zeta * torch.sqrt(e.abs()) * torch.sign(e) + z2[:, i - 1]  # eq. 13
                W_i = w[:, i - 1]
                z1s.append(Wd_i)
            z_i = x[:, i] - W_i
            xi_i = z_i - r[:, i]
            K_i = kb[i] ** 4 - xi_i ** 4
            S_i = _fuzzy_S(torch.stack([x[:, i], W_i, Wd_i, xi_i], dim=1))
            B_i = self.kb_rate_sign * xi_i * kbd[i] / kb[i]
            base = (-self.c[i] * z_i - th[:, i] * xi_i ** 3 * S_i / (2 * self.a[i] ** 2 * K_i)
                    - 0.75 * xi_i * K_i.pow(-1.0 / 3.0) + B_i)
            alpha.append(base + xdd if i == 0 else base - 0.25 * xi_i * K_i)
            xis.append(xi_i); Ks.append(K_i); Ss.append(S_i)
        v = alpha[n - 1] / self.m_hat
        u = _dead_zone(v, **self.dz)
        z1 = torch.stack(z1s, dim=1)
        A = torch.stack(alpha, dim=1)
        xi, K, S = torch.stack(xis, 1), torch.stack(Ks, 1), torch.stack(Ss, 1)

        dx = plant_drift(self.example, x, u)
        dw = z1
        dz2 = -self.zeta_m * torch.sign(z2 - z1)
        dr = -self.c * r
        dr = torch.cat([dr[:, :-1] + w - A[:, :-1] + r[:, 1:], dr[:, -1:]], dim=1)   # eqs. 26, 40, 54
        dth = self.gam * xi ** 6 * S / (2 * self.a ** 2 * K ** 2) - self.sig * th
        return torch.cat([dx, dw, dz2, dr, dth], dim=1)

    def g(self, t, y):
        """(paths, 13, 1): h(x) for the plant rows, zero for the controller states."""
        G = torch.zeros(y.shape[0], y.shape[1], 1, dtype=y.dtype, device=y.device)
        G[:, 0:3] = plant_diffusion(self.example, y[:, 0:3])
        return G


def initial_state(example: int, n_paths: int, dtype=torch.float64) -> torch.Tensor:
    ex = get_example(example)
    row = torch.cat([torch.as_tensor(ex.x0), torch.zeros(4), torch.as_tensor(ex.r0),
                     torch.as_tensor(ex.theta0)]).to(dtype)
    return row.expand(n_paths, -1).clone()


class GridBrownian(BaseBrownian):
    """Brownian path fixed by standard normals eps (steps, paths, r):
    W(k dt) = sqrt(dt) sum_{j<k} eps[j], linearly interpolated in between, so the
    increment over [t_k, t_{k+1}] is exactly sqrt(dt) eps[k].  The interpolation only
    matters for the round-off sized extra step torchsde may take when its
    accumulated time falls a hair short of t1."""

    __slots__ = ("_W", "_dt", "_steps", "_inc")

    def __init__(self, eps: torch.Tensor, dt: float):
        steps, paths, r = eps.shape
        W = torch.zeros(steps + 1, paths, r, dtype=eps.dtype, device=eps.device)
        W[1:] = torch.cumsum(math.sqrt(dt) * eps, dim=0)
        self._W, self._dt, self._steps = W, float(dt), steps
        # exact increments for on-grid queries (cumsum differences are not bit-exact)
        self._inc = math.sqrt(dt) * eps

    def _at(self, t: float) -> torch.Tensor:
        s = min(max(t / self._dt, 0.0), float(self._steps))
        k = min(int(math.floor(s)), self._steps - 1)
        fr = s - k
        return self._W[k] + fr * (self._W[k + 1] - self._W[k])

    def __call__(self, ta, tb=None, return_U=False, return_A=False):
        if tb is None:
            return self._at(float(ta))
        ta, tb = float(ta), float(tb)
        ka, kb = ta / self._dt, tb / self._dt
        k = int(round(ka))
        if abs(ka - k) < 1e-6 and abs(kb - (k + 1)) < 1e-6 and 0 <= k < self._steps:
            return self._inc[k]                 # a regular step [t_k, t_{k+1}]
        return self._at(tb) - self._at(ta)      # round-off sliver (or off-grid query)

    def __repr__(self):
        return f"GridBrownian(steps={self._steps}, dt={self._dt})"

    @property
    def dtype(self):
        return self._W.dtype

    @property
    def device(self):
        return self._W.device

    @property
    def shape(self):
        return tuple(self._W.shape[1:])

    @property
    def levy_area_approximation(self):
        return "none"


def simulate_torchsde(example: int, gains: Optional[dict], n_paths: int, t_final: float,
                      dt: float, seed: Optional[int], dtype=torch.float64, *,
                      eps: Optional[torch.Tensor] = None, bm: str = "interval",
                      kb_rate_sign: float = 1.0, m_hat: float = 1.0) -> torch.Tensor:
    """Integrate the closed loop with torchsde.sdeint(method="euler") and return the
    final extended state y(t_final), shape (n_paths, 13).

    Noise: eps (steps, paths, 1) given -> GridBrownian on those normals (steps must equal
    round(t_final/dt)); otherwise bm="interval" uses torchsde.BrownianInterval(entropy=seed),
    bm="grid" draws eps with torch.Generator(seed) and uses GridBrownian.
    No failure handling (see module docstring)."""
    gains = paper_gains(example) if gains is None else gains
    sde = ClosedLoopSDE(example, gains, kb_rate_sign=kb_rate_sign, m_hat=m_hat, dtype=dtype)
    y0 = initial_state(example, n_paths, dtype)
    ts = torch.tensor([0.0, t_final], dtype=dtype)
    steps = int(round(t_final / dt))
    if eps is not None:
        eps = eps.to(dtype)
        if eps.shape[0] != steps or eps.shape[1] != n_paths:
            raise ValueError(f"eps shape {tuple(eps.shape)} does not match steps={steps}, paths={n_paths}")
        brown = GridBrownian(eps, dt)
    elif bm == "grid":
        gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
        brown = GridBrownian(torch.randn(steps, n_paths, 1, generator=gen, dtype=dtype), dt)
    else:
        brown = torchsde.BrownianInterval(t0=0.0, t1=t_final, size=(n_paths, 1), dtype=dtype,
                                          entropy=seed)
    with torch.no_grad():
        ys = torchsde.sdeint(sde, y0, ts, method="euler", dt=dt, bm=brown)
    return ys[-1]


def throughput(n_paths: int, steps: int, *, example: int = 1, dt: float = 1e-3,
               bm: str = "interval", dtype=torch.float64) -> float:
    """Time one simulate_torchsde run (paper gains) and return path-steps per second."""
    t0 = time.perf_counter()
    simulate_torchsde(example, None, n_paths, steps * dt, dt, seed=0, dtype=dtype, bm=bm)
    return n_paths * steps / (time.perf_counter() - t0)


if __name__ == "__main__":
    for bmk in ("interval", "grid"):
        for P in (16, 1024):
            print(f"torchsde bm={bmk} paths={P}: {throughput(P, 1000, bm=bmk):.3e} path-steps/s")
