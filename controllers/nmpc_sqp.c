/* The NMPC's Gauss-Newton SQP for the box-constrained problem of controllers/nmpc_solver.py,
 * compiled into one library with the CasADi-generated functions of that module (nmpc_fgw,
 * nmpc_f, nmpc_impulse, nmpc_eval).
 *
 * Sizes are set at compile time: TIVA_N (horizon) and TIVA_NW = 2 TIVA_N (inputs).
 *
 * The method, on J(U) over lb <= U <= ub:
 *   - at U, with gradient g: the KKT residual r = max_i |U_i - clip(U_i - g_i)| (zero exactly at
 *     a KKT point); stop when r <= tol;
 *   - the step d minimises the quadratic model g'd + d'Hd/2 over lb - U <= d <= ub - U, with
 *     the Hessian of nmpc_solver.py (the Gauss-Newton term of the tracking cost, the exact
 *     Hessian of the quartic input term and a small Levenberg term: positive definite). The QP
 *     is solved exactly by a primal active-set method on the bounds (Nocedal and Wright,
 *     Numerical Optimization, 2nd ed., section 16.5), started from the bounds U sits on that
 *     the gradient pushes against, one Cholesky factorisation of the free block per change of
 *     the working set; a change may add every bound the free minimiser crosses (when that
 *     lowers the model more than the step to the first one) and, in the first rounds,
 *     release every bound whose multiplier pulls away (the model decreases at every change;
 *     the rounds after release one bound at a time, as the method does);
 *   - Armijo backtracking on J along d (the model's decrease g'd < 0), with a tolerance of
 *     the rounding of J so that the last steps, whose decrease is below it, are taken.
 * Every evaluation of the cost is the generated code's; the Hessian is assembled here from the
 * generated impulse responses and weights, in the order of nmpc_solver.py's symbolic one.
 */

#include <math.h>
#include <string.h>

#ifndef casadi_int
#define casadi_int long long int
#endif
#ifndef TIVA_N
#error "TIVA_N (the horizon) must be defined"
#endif
#define TIVA_NW (2 * TIVA_N)

int nmpc_fgw(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int nmpc_fgw_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
int nmpc_f(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int nmpc_f_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
int nmpc_impulse(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int nmpc_impulse_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                      casadi_int* sz_w);
int nmpc_eval(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int nmpc_eval_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);

/* Armijo constant, backtracking factor and the most halvings of one line search. */
#define ARMIJO 1e-4
#define BACKTRACK 0.5
#define MAX_HALVINGS 40
/* Relative rounding of J allowed in the Armijo test. */
#define ROUNDING 1e-13
/* Most changes of the QP's working set, per input. */
#define QP_CHANGES_PER_INPUT 4
/* Rounds of the QP in which every bound that pulls away is released at once. */
#define MULTI_RELEASE_ROUNDS 8

/* Status codes, as tiva_nmpc_solve returns them (nmpc_solver.py names them). */
#define ST_CONVERGED 0
#define ST_MAX_ITER 1
#define ST_LINE_SEARCH 2
#define ST_NOT_FINITE 3
#define ST_NOT_POSITIVE 4
#define ST_WORKSPACE 5
#define ST_QP_LIMIT 6

#define MAX_ARGS 8

/* The generated functions' workspace, shared by the four (the largest of each). */
static casadi_int work_sizes(casadi_int* n_iw, casadi_int* n_w) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, most_args = 0;
  int (*works[4])(casadi_int*, casadi_int*, casadi_int*, casadi_int*) = {
      nmpc_fgw_work, nmpc_f_work, nmpc_impulse_work, nmpc_eval_work};
  *n_iw = 0;
  *n_w = 0;
  for (int i = 0; i < 4; ++i) {
    works[i](&sz_arg, &sz_res, &sz_iw, &sz_w);
    if (sz_arg > most_args) most_args = sz_arg;
    if (sz_res > most_args) most_args = sz_res;
    if (sz_iw > *n_iw) *n_iw = sz_iw;
    if (sz_w > *n_w) *n_w = sz_w;
  }
  return most_args;
}

/* Doubles of workspace tiva_nmpc_solve needs (the caller provides them). */
long long tiva_nmpc_work_size(void) {
  casadi_int n_iw, n_w;
  work_sizes(&n_iw, &n_w);
  /* H, its free block, impulses, weights, gradient, trial point, step, the QP's target and
   * upper bounds;
   * the generated code's iw (as doubles: the same size) and w */
  return (long long)(2 * TIVA_NW * TIVA_NW + 3 * TIVA_N + 5 * TIVA_NW + n_iw + n_w);
}

long long tiva_nmpc_horizon(void) { return TIVA_N; }

static int all_finite(const double* v, int n) {
  double s = 0.0;
  for (int i = 0; i < n; ++i) s += v[i] * 0.0;
  return s == 0.0;
}

static double clip(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* H (TIVA_NW x TIVA_NW, row-major, both triangles) at inputs u: for inputs (i, a) and (j, b),
 * 2 sum_{k >= max(i, j)} BIS'(I_k)^2 g_a[k - i] g_b[k - j] (weight[k] = 2 BIS'(I_k)^2) plus,
 * on the diagonal blocks, 8 (R u_k)(R u_k)' + 4 q_k R + the regularisation. */
static void hessian(const double* impulse, const double* weight, const double* u,
                    const double* r_weight, double regularisation, double* h) {
  /* row (i, a), accumulated over k in increasing order (each entry's sum is the symbolic
   * one's, term by term), the columns (j, b), i <= j <= k, side by side: contiguous runs over
   * j of the impulse responses reversed, g_b[k - j] = reversed_b[N - 1 - k + j] */
  double reversed[2][TIVA_N], row[2][TIVA_N];
  for (int m = 0; m < TIVA_N; ++m) {
    reversed[0][m] = impulse[TIVA_N - 1 - m];
    reversed[1][m] = impulse[2 * TIVA_N - 1 - m];
  }
  for (int i = 0; i < TIVA_N; ++i) {
    for (int a = 0; a < 2; ++a) {
      const double* ga = impulse + a * TIVA_N;
      for (int j = i; j < TIVA_N; ++j) row[0][j] = row[1][j] = 0.0;
      for (int k = i; k < TIVA_N; ++k) {
        const double scaled = weight[k] * ga[k - i];
        const double* gp = reversed[0] + TIVA_N - 1 - k;
        const double* gr = reversed[1] + TIVA_N - 1 - k;
        for (int j = i; j <= k; ++j) {
          row[0][j] += scaled * gp[j];
          row[1][j] += scaled * gr[j];
        }
      }
      const int r = 2 * i + a;
      for (int c = r; c < TIVA_NW; ++c) {
        const double v = row[c & 1][c >> 1];
        h[r * TIVA_NW + c] = v;
        h[c * TIVA_NW + r] = v;
      }
    }
  }
  for (int k = 0; k < TIVA_N; ++k) {
    const double ru[2] = {r_weight[0] * u[2 * k], r_weight[1] * u[2 * k + 1]};
    const double q = r_weight[0] * (u[2 * k] * u[2 * k]) + r_weight[1] * (u[2 * k + 1] * u[2 * k + 1]);
    for (int a = 0; a < 2; ++a) {
      for (int b = 0; b < 2; ++b) {
        double extra = 8.0 * ru[a] * ru[b];
        if (a == b) extra += 4.0 * q * r_weight[a] + regularisation;
        h[(2 * k + a) * TIVA_NW + 2 * k + b] += extra;
      }
    }
  }
}

/* nmpc_eval at x: [cost, KKT residual, U, gradient, BIS] at U = clip(x) (nmpc_solver.py). */
int tiva_nmpc_eval(const double* x, const double* p, double* out, double* work) {
  casadi_int n_iw, n_w;
  work_sizes(&n_iw, &n_w);
  casadi_int* iw = (casadi_int*)work;
  double* cw = (double*)(iw + n_iw);
  const double* arg[MAX_ARGS] = {x, p};
  double* res[MAX_ARGS] = {out};
  return nmpc_eval(arg, res, iw, cw, 0);
}

/* The Hessian alone (for the tests: it must equal the symbolic one of nmpc_solver.py). */
int tiva_nmpc_hessian(const double* u, const double* p, const double* r_weight,
                      double regularisation, double* h, double* work) {
  casadi_int n_iw, n_w;
  work_sizes(&n_iw, &n_w);
  double* impulse = work;
  double* weight = impulse + 2 * TIVA_N;
  double* grad = weight + TIVA_N;
  casadi_int* iw = (casadi_int*)(grad + TIVA_NW);
  double* cw = (double*)(iw + n_iw);
  double f;
  const double* arg[MAX_ARGS] = {u, p};
  double* res[MAX_ARGS] = {impulse};
  nmpc_impulse(arg + 1, res, iw, cw, 0);
  res[0] = &f;
  res[1] = grad;
  res[2] = weight;
  nmpc_fgw(arg, res, iw, cw, 0);
  hessian(impulse, weight, u, r_weight, regularisation, h);
  return 0;
}

/* Cholesky factor (lower, in place) of the n x n row-major a; 0 if not positive definite.
 * Right-looking: each column's update of the trailing rows is a run of independent products. */
static int cholesky(double* a, int n) {
  for (int j = 0; j < n; ++j) {
    double* aj = a + j * n;
    if (!(aj[j] > 0.0)) return 0;
    const double d = sqrt(aj[j]);
    aj[j] = d;
    double column[TIVA_NW]; /* L's column j, contiguous */
    for (int i = j + 1; i < n; ++i) column[i] = a[i * n + j] /= d;
    for (int i = j + 1; i < n; ++i) {
      double* ai = a + i * n;
      const double lij = column[i];
      for (int k = j + 1; k <= i; ++k) ai[k] -= lij * column[k];
    }
  }
  return 1;
}

/* Solve (L L') x = b in place (b becomes x). */
static void cholesky_solve(const double* l, int n, double* b) {
  for (int i = 0; i < n; ++i) {
    double s = b[i];
    for (int k = 0; k < i; ++k) s -= l[i * n + k] * b[k];
    b[i] = s / l[i * n + i];
  }
  for (int i = n - 1; i >= 0; --i) {
    double s = b[i];
    for (int k = i + 1; k < n; ++k) s -= l[k * n + i] * b[k];
    b[i] = s / l[i * n + i];
  }
}

/* The QP's model g'd + d'Hd/2. */
static double model_value(const double* h, const double* g, const double* d) {
  double value = 0.0;
  for (int i = 0; i < TIVA_NW; ++i) {
    const double* hrow = h + i * TIVA_NW;
    double hd = 0.0;
    for (int j = 0; j < TIVA_NW; ++j) hd += hrow[j] * d[j];
    value += d[i] * (g[i] + 0.5 * hd);
  }
  return value;
}

/* The box QP: minimise g'd + d'Hd/2 over lo <= d <= hi (lo <= 0 <= hi), from d = 0. at[i]:
 * -1 or +1 if i starts in the working set at its lower or upper bound (where that bound is 0),
 * 0 if free; on return the final working set. Returns 0, or ST_NOT_POSITIVE, ST_QP_LIMIT. */
static int box_qp(const double* h, const double* g, const double* lo, const double* hi,
                  double* d, int* at, double* hff, double* target) {
  int free_set[TIVA_NW];
  double clipped[TIVA_NW];
  int pulling[TIVA_NW];
  for (int i = 0; i < TIVA_NW; ++i) d[i] = 0.0;
  for (int change = 0; change <= QP_CHANGES_PER_INPUT * TIVA_NW; ++change) {
    int nf = 0;
    for (int i = 0; i < TIVA_NW; ++i)
      if (!at[i]) free_set[nf++] = i;
    /* the minimiser over the free inputs, the others held: H_FF d_F = -(g_F + H_FW d_W) */
    for (int a = 0; a < nf; ++a) {
      const int i = free_set[a];
      const double* hrow = h + i * TIVA_NW;
      double s = -g[i];
      for (int j = 0; j < TIVA_NW; ++j)
        if (at[j]) s -= hrow[j] * d[j];
      target[a] = s;
      for (int b = 0; b <= a; ++b) hff[a * nf + b] = hrow[free_set[b]];
    }
    if (nf > 0) {
      if (!cholesky(hff, nf)) return ST_NOT_POSITIVE;
      cholesky_solve(hff, nf, target);
    }
    /* the longest step towards it that stays within the bounds */
    double step = 1.0;
    int blocking = -1, blocking_side = 0;
    for (int a = 0; a < nf; ++a) {
      const int i = free_set[a];
      const double move = target[a] - d[i];
      if (move < 0.0 && d[i] + move < lo[i]) {
        const double room = (lo[i] - d[i]) / move;
        if (room < step) step = room, blocking = i, blocking_side = -1;
      } else if (move > 0.0 && d[i] + move > hi[i]) {
        const double room = (hi[i] - d[i]) / move;
        if (room < step) step = room, blocking = i, blocking_side = 1;
      }
    }
    if (blocking >= 0) {
      /* Two feasible candidates: the step to the first bound met, that bound added to the
       * working set (the method's own), or the minimiser clipped to the bounds, every bound
       * it crosses added at once. The lower model value wins: from a poor start (a model
       * never used before) the second finds the active set in a few factorisations instead
       * of one per bound, and the model still decreases at every change. */
      for (int i = 0; i < TIVA_NW; ++i) clipped[i] = d[i];
      for (int a = 0; a < nf; ++a) {
        const int i = free_set[a];
        clipped[i] = clip(target[a], lo[i], hi[i]);
        d[i] += step * (target[a] - d[i]);
      }
      d[blocking] = blocking_side < 0 ? lo[blocking] : hi[blocking];
      if (model_value(h, g, clipped) < model_value(h, g, d)) {
        for (int a = 0; a < nf; ++a) {
          const int i = free_set[a];
          d[i] = clipped[i];
          if (target[a] < lo[i]) at[i] = -1;
          else if (target[a] > hi[i]) at[i] = 1;
        }
      } else {
        at[blocking] = blocking_side;
      }
      continue;
    }
    for (int a = 0; a < nf; ++a) d[free_set[a]] = target[a];
    /* at the minimiser over the free inputs: the working set's multipliers, g + H d, must
     * push against their bounds; release the one that pulls away most (in the first rounds,
     * every one that pulls away) */
    int release = -1;
    double worst = 0.0;
    for (int i = 0; i < TIVA_NW; ++i) {
      if (!at[i]) continue;
      const double* hrow = h + i * TIVA_NW;
      double s = g[i];
      for (int j = 0; j < TIVA_NW; ++j) s += hrow[j] * d[j];
      const double pull = at[i] < 0 ? -s : s; /* > 0: wants to leave the bound */
      pulling[i] = pull > 0.0;
      if (pull > worst) worst = pull, release = i;
    }
    if (release < 0) return 0;
    if (change < MULTI_RELEASE_ROUNDS) {
      for (int i = 0; i < TIVA_NW; ++i)
        if (at[i] && pulling[i]) at[i] = 0;
    } else {
      at[release] = 0;
    }
  }
  return ST_QP_LIMIT;
}

/* Minimise the NMPC cost from the warm start x0 (clipped to [lb, ub]) for the parameters p.
 * x: the result (feasible). info: [iterations]. Returns the status. */
int tiva_nmpc_solve(const double* x0, const double* p, const double* lb, const double* ub,
                    const double* r_weight, double regularisation, double tol, int max_iter,
                    double* x, double* info, double* work, long long work_doubles) {
  casadi_int n_iw, n_w;
  if (work_sizes(&n_iw, &n_w) > MAX_ARGS) return ST_WORKSPACE;
  if (work_doubles < tiva_nmpc_work_size()) return ST_WORKSPACE;
  double* h = work;
  double* hff = h + TIVA_NW * TIVA_NW;
  double* impulse = hff + TIVA_NW * TIVA_NW;
  double* weight = impulse + 2 * TIVA_N;
  double* grad = weight + TIVA_N;
  double* trial = grad + TIVA_NW;
  double* dir = trial + TIVA_NW;
  double* target = dir + TIVA_NW;
  double* hi = target + TIVA_NW;
  casadi_int* iw = (casadi_int*)(hi + TIVA_NW);
  double* cw = (double*)(iw + n_iw);
  int at[TIVA_NW];
  const double* arg[MAX_ARGS] = {x, p};
  double* res[MAX_ARGS] = {impulse};
  double f, f_trial;
  int iter = 0, status = ST_MAX_ITER;

  for (int i = 0; i < TIVA_NW; ++i) x[i] = clip(x0[i], lb[i], ub[i]);
  nmpc_impulse(arg + 1, res, iw, cw, 0);
  res[0] = &f;
  res[1] = grad;
  res[2] = weight;
  nmpc_fgw(arg, res, iw, cw, 0);

  for (;;) {
    if (!(all_finite(grad, TIVA_NW) && all_finite(&f, 1) && all_finite(impulse, 2 * TIVA_N))) {
      status = ST_NOT_FINITE;
      break;
    }
    double kkt = 0.0;
    for (int i = 0; i < TIVA_NW; ++i) {
      const double r = fabs(x[i] - clip(x[i] - grad[i], lb[i], ub[i]));
      if (r > kkt) kkt = r;
    }
    if (kkt <= tol) {
      status = ST_CONVERGED;
      break;
    }
    if (iter >= max_iter) {
      status = ST_MAX_ITER;
      break;
    }
    ++iter;
    double* lo = trial; /* the QP's lower bounds on d, scratch until the line search */
    for (int i = 0; i < TIVA_NW; ++i) {
      lo[i] = lb[i] - x[i];
      hi[i] = ub[i] - x[i];
      at[i] = (lo[i] == 0.0 && grad[i] > 0.0) ? -1 : ((hi[i] == 0.0 && grad[i] < 0.0) ? 1 : 0);
    }
    hessian(impulse, weight, x, r_weight, regularisation, h);
    const int qp = box_qp(h, grad, lo, hi, dir, at, hff, target);
    if (qp != 0) {
      status = qp;
      break;
    }
    double slope = 0.0;
    for (int i = 0; i < TIVA_NW; ++i) slope += grad[i] * dir[i];
    /* Armijo: J(U + t d) <= J(U) + sigma t g'd, to the rounding of J */
    double t = 1.0;
    int accepted = 0;
    for (int halving = 0; halving <= MAX_HALVINGS; ++halving) {
      for (int i = 0; i < TIVA_NW; ++i) trial[i] = clip(x[i] + t * dir[i], lb[i], ub[i]);
      arg[0] = trial;
      res[0] = &f_trial;
      res[1] = 0;
      res[2] = 0;
      nmpc_f(arg, res, iw, cw, 0);
          if (f_trial <= f + ARMIJO * t * slope + ROUNDING * fabs(f)) {
        accepted = 1;
        break;
      }
      t *= BACKTRACK;
    }
    arg[0] = x;
    if (!accepted) {
      status = ST_LINE_SEARCH;
      break;
    }
    memcpy(x, trial, sizeof(double) * TIVA_NW);
    res[0] = &f;
    res[1] = grad;
    res[2] = weight;
    nmpc_fgw(arg, res, iw, cw, 0);
    }
  info[0] = (double)iter;
  return status;
}
