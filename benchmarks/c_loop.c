/* Scalar C reference of the closed loop of paper example 1 (SPEC sections 3-5), the paper's
 * controller structure, float64: the speed bar for the compiled torch forward
 * (benchmarks/c_loop.py builds it with -O3 -march=native and times both on the same noise).
 *
 * Written from SPEC.md and benchmarks/numpy_loop.py, without anything from cfc_torch. The
 * scheme is SPEC section 4's reference scheme: at t_k the channels in sequence (eq. 13 filter,
 * eq. 14 errors, the barrier K_i, the fuzzy basis S_i of eqs. 73-74, the laws of eqs. 25, 39
 * and 53), the dead zone (eqs. 2-4), then explicit Euler / Euler-Maruyama with every
 * derivative at s_k. One path at a time, one step after another: a plain scalar loop, the
 * time functions (x_d, kb_i, kb_i', kc_i) tabulated once per step before the path loop.
 *
 * Failure and violation bookkeeping as in numpy_loop.simulate_numpy: a path fails at t_k when
 * some K_i <= 0, a state entry is non-finite or above 1e6 in size, or v is non-finite, and then
 * stays frozen; an Euler candidate that is non-finite fails the path at t_{k+1} and keeps s_k.
 * A path violates at the first k with |x_i| >= kc_i(t_k) or at its failure.
 */
#include <math.h>
#include <stdint.h>

#define N 3
#define RULES 7
#define ROWS 13 /* x_1..3 | w_2, w_3 | zeta_{2,2}, zeta_{3,2} | r_1..3 | theta_1..3 */
#define FAIL_ABS 1e6

typedef struct {
    double c[N], a[N], gamma[N], sigma[N];
    double zeta, zeta_m, m_hat;
    double kb_offset[N], kb_amplitude[N], kb_omega[N]; /* kb_i(t) = offset + amplitude sin(omega t) */
} Design;

typedef struct { /* per step, shared by all paths */
    double xd, xdd, kb[N], kbd[N], kc[N];
} TimeRow;

static double sign(double v) { return (v > 0.0) - (v < 0.0); }

/* S = sum_l phi_l(X)^2, phi the softmax over the 7 rules of sum_j log mu_l(X_j),
 * mu_l(s) = exp(-(s - (l - 4))^2 / 2)   (eqs. 73-74, SPEC 3.2 and E2). */
static double fuzzy_basis(const double X[4]) {
    double logm[RULES], top = -INFINITY;
    for (int l = 0; l < RULES; ++l) {
        double centre = (double)(l - 3), s = 0.0;
        for (int j = 0; j < 4; ++j) {
            double d = X[j] - centre;
            s += d * d;
        }
        logm[l] = -0.5 * s;
        if (logm[l] > top) top = logm[l];
    }
    double sum = 0.0, sum2 = 0.0;
    for (int l = 0; l < RULES; ++l) {
        double e = exp(logm[l] - top);
        sum += e;
        sum2 += e * e;
    }
    return sum2 / (sum * sum);
}

static double dead_zone(double v) { /* eqs. 2-4, example 1: c_r 0.4, c_l -1.9, m_r 1.0, m_l 1.2 */
    if (v >= 0.4) return 1.0 * (v - 0.4);
    if (v <= -1.9) return 1.2 * (v + 1.9);
    return 0.0;
}

/* SPEC 4 steps 1-3 at s_k and the time derivatives ds of every row; returns v, writes K. */
static double controller(const double *s, const TimeRow *T, const Design *g, double *ds, double K[N]) {
    const double *x = s, *w = s + 3, *z2 = s + 5, *r = s + 7, *th = s + 10;
    double alpha[N], xi[N], S[N], z1[N - 1];
    for (int i = 0; i < N; ++i) {
        double Wi = T->xd, Wdi = T->xdd;
        if (i >= 1) { /* eq. 13: zeta_{i,1} from w_i and alpha_{i-1} */
            double e = w[i - 1] - alpha[i - 1];
            z1[i - 1] = -g->zeta * sqrt(fabs(e)) * sign(e) + z2[i - 1];
            Wi = w[i - 1];
            Wdi = z1[i - 1];
        }
        double z = x[i] - Wi; /* eq. 14 */
        xi[i] = z - r[i];
        double kb2 = T->kb[i] * T->kb[i], xi2 = xi[i] * xi[i];
        K[i] = kb2 * kb2 - xi2 * xi2; /* SPEC 3.1 */
        double X[4] = {x[i], Wi, Wdi, xi[i]};
        S[i] = fuzzy_basis(X);
        double B = xi[i] * T->kbd[i] / T->kb[i]; /* SPEC E3 */
        double a2 = g->a[i] * g->a[i];
        double base = -g->c[i] * z - th[i] * xi2 * xi[i] * S[i] / (2.0 * a2 * K[i])
                      - 0.75 * xi[i] * pow(K[i], -1.0 / 3.0) + B; /* SPEC E4 */
        alpha[i] = (i == 0) ? base + T->xdd : base - 0.25 * xi[i] * K[i]; /* eqs. 25, 39, 53 */
    }
    double v = alpha[N - 1] / g->m_hat; /* eq. 53, E5 */
    double u = dead_zone(v);
    /* plant drift and the controller states' rates (eqs. 1, 13, 26/40/54, 27/41/55) */
    double x1 = x[0], x2 = x[1], x3 = x[2];
    ds[0] = x2 + 0.2 * (x2 + x3) + cos(x2);
    ds[1] = x3 + 0.1 * cos((x1 + x3) * x2) + sin(x1 * x3);
    ds[2] = u + x2 * x3 + sin(x2) * cos(x1);
    for (int i = 0; i < N - 1; ++i) {
        ds[3 + i] = z1[i];
        ds[5 + i] = -g->zeta_m * sign(z2[i] - z1[i]);
    }
    for (int i = 0; i < N; ++i) {
        double next = (i < N - 1) ? w[i] - alpha[i] + r[i + 1] : 0.0;
        ds[7 + i] = next - g->c[i] * r[i];
        double a2 = g->a[i] * g->a[i], xi3 = xi[i] * xi[i] * xi[i];
        ds[10 + i] = g->gamma[i] * xi3 * xi3 * S[i] / (2.0 * a2 * K[i] * K[i]) - g->sigma[i] * th[i];
    }
    return v;
}

static int bad_state(const double *s) {
    for (int j = 0; j < ROWS; ++j)
        if (!isfinite(s[j]) || fabs(s[j]) > FAIL_ABS) return 1;
    return 0;
}

static void tabulate(TimeRow *T, int64_t steps, double dt, const Design *g) {
    for (int64_t k = 0; k <= steps; ++k) {
        double t = (double)k * dt;
        T[k].xd = 0.4 * sin(t);
        T[k].xdd = 0.4 * cos(t);
        for (int i = 0; i < N; ++i) {
            T[k].kb[i] = g->kb_offset[i] + g->kb_amplitude[i] * sin(g->kb_omega[i] * t);
            T[k].kbd[i] = g->kb_amplitude[i] * g->kb_omega[i] * cos(g->kb_omega[i] * t);
        }
        T[k].kc[0] = 4.0 + 0.3 * sin(0.22 * t);
        T[k].kc[1] = 4.0 + sin(t);
        T[k].kc[2] = 6.5 + 2.0 * sin(2.0 * t);
    }
}

/* One path over steps Euler steps. eps: its steps standard normals. state: ROWS entries, the
 * initial state in, the final state out. Returns the violation index (steps + 1: none), writes
 * the failure index (steps + 1: none) and the sum of e^2 over late_from <= k < steps. */
static int64_t run_path(double *state, const double *eps, const TimeRow *T, int64_t steps, double dt,
                        int64_t late_from, const Design *g, int64_t *failed_at, double *late_e2) {
    double s[ROWS], ds[ROWS] = {0.0}, cand[ROWS], K[N], sqdt = sqrt(dt);
    for (int j = 0; j < ROWS; ++j) s[j] = state[j];
    int64_t violated_at = steps + 1, fail = steps + 1;
    double acc = 0.0;
    for (int64_t k = 0; k <= steps; ++k) {
        const TimeRow *Tk = T + k;
        if (fail > steps) {
            double v = controller(s, Tk, g, ds, K);
            if (K[0] <= 0.0 || K[1] <= 0.0 || K[2] <= 0.0 || bad_state(s) || !isfinite(v)) fail = k;
        }
        if (violated_at > steps && (fail <= k || fabs(s[0]) >= Tk->kc[0] || fabs(s[1]) >= Tk->kc[1] ||
                                    fabs(s[2]) >= Tk->kc[2]))
            violated_at = k;
        if (k >= late_from && k < steps) { /* rectangle rule over [t_late, T) */
            double e = s[0] - Tk->xd;
            acc += e * e;
        }
        if (k == steps || fail <= k) continue; /* failed paths stay frozen */
        double dW = sqdt * eps[k], x1 = s[0], x2 = s[1], x3 = s[2];
        double h[N] = {0.3 * (0.2 + sin(x1)), 0.3 * x1 * x2, 0.1 * (1.0 + cos(x3))};
        int finite = 1;
        for (int j = 0; j < ROWS; ++j) {
            cand[j] = s[j] + ds[j] * dt + (j < N ? h[j] * dW : 0.0);
            finite &= isfinite(cand[j]);
        }
        if (!finite) {
            fail = k + 1;
            continue;
        }
        for (int j = 0; j < ROWS; ++j) s[j] = cand[j];
    }
    for (int j = 0; j < ROWS; ++j) state[j] = s[j];
    *failed_at = fail;
    *late_e2 = acc;
    return violated_at;
}

/* The batch: paths paths, each row of eps (paths, steps) its noise, state (paths, ROWS) in and
 * out; tables: scratch for steps + 1 TimeRow (5 + 3N doubles each). */
void simulate(const Design *g, double *state, const double *eps, int64_t paths, int64_t steps, double dt,
              int64_t late_from, void *tables, int64_t *violated_at, int64_t *failed_at, double *late_e2) {
    TimeRow *T = (TimeRow *)tables;
    tabulate(T, steps, dt, g);
    for (int64_t p = 0; p < paths; ++p)
        violated_at[p] = run_path(state + p * ROWS, eps + p * steps, T, steps, dt, late_from, g, failed_at + p,
                                  late_e2 + p);
}

int64_t time_row_doubles(void) { return (int64_t)(sizeof(TimeRow) / sizeof(double)); }
