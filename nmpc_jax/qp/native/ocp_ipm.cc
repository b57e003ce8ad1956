// The interior-point method of nmpc_jax/qp/ipm.py (Mehrotra predictor-corrector with a Riccati
// recursion) as one XLA FFI CPU kernel: the whole solve of one OCP QP in one call.
//
// Why: on a CPU, XLA runs the Python version as ~3,500 kernels per IPM iteration (a sequential
// scan over the stages, dozens of sub-microsecond kernels per stage), and their launch costs, not
// the arithmetic, set the time.  Here each stage is a few dense loops over row-major blocks.
//
// The algorithm, its order of operations and every test are those of ``ipm._solve_qp`` (read
// that docstring for the equations); the two agree to round-off and in their iteration counts
// (tests/test_qp_native.py).  Leading batch dimensions (jax.vmap, vmap_method="broadcast_all")
// are looped over here, the robots shared out over XLA's CPU thread pool (``parallel_for``):
// each robot is solved by the same code on its own thread's work arrays, so its result does not
// depend on the thread, the batch or the other robots, and one robot's failure never touches
// another's result.
//
// Layout, per robot, row-major: Q (N+1, nx, nx), S (N, nu, nx), R (N, nu, nu), q (N+1, nx),
// r (N, nu), A (N, nx, nx), B (N, nx, nu), b (N, nx), C (N, nc, nx), D (N, nc, nu), d (N, nc),
// x0 (nx), warm start x (N+1, nx), u (N, nu), pi (N, nx), lam (N, nc), s (N, nc).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <vector>

#include "parallel_for.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using nmpc_native::parallel_for;

namespace {

constexpr int32_t kRunning = -1;
constexpr int32_t kSuccess = 0;
constexpr int32_t kMaxIterations = 1;
constexpr int32_t kNonfinite = 2;
constexpr int32_t kNotPositiveDefinite = 3;
constexpr int32_t kInfeasible = 4;

// NaN-propagating max / min, as jnp.max / jnp.minimum.
template <typename T>
inline T nmax(T a, T b) {
  if (std::isnan(a)) return a;
  if (std::isnan(b)) return b;
  return a > b ? a : b;
}
template <typename T>
inline T nmin(T a, T b) {
  if (std::isnan(a)) return a;
  if (std::isnan(b)) return b;
  return a < b ? a : b;
}

// max(init, max_i f(a_i)) with NaN propagated (jnp.max), as a vectorisable reduction.
template <typename T, typename F>
inline T reduce_max(const T* __restrict__ a, int64_t n, T init, F f) {
  T m = init;
  int nan = 0;
#pragma omp simd reduction(max : m) reduction(| : nan)
  for (int64_t i = 0; i < n; ++i) {
    const T v = f(a[i], i);
    nan |= v != v;
    m = v > m ? v : m;
  }
  return nan ? std::numeric_limits<T>::quiet_NaN() : m;
}

template <typename T>
T amax_abs(const T* a, int64_t n) {
  return reduce_max(a, n, T(0), [](T v, int64_t) { return std::abs(v); });
}

template <typename T>
bool all_zero(const T* __restrict__ a, int64_t n) {
  bool zero = true;
  for (int64_t i = 0; i < n; ++i) zero &= a[i] == T(0);
  return zero;
}

// a - a is 0 for finite a and NaN for inf or NaN: a reduction the compiler vectorises, kept
// in 16 partial sums (4 vector registers of doubles) so that the additions do not wait on
// each other.
template <typename T>
bool all_finite(const T* __restrict__ a, int64_t n) {
  constexpr int64_t K = 16;
  T acc[K] = {};
  int64_t i = 0;
  for (; i + K <= n; i += K) {
#pragma omp simd
    for (int64_t j = 0; j < K; ++j) acc[j] += a[i + j] - a[i + j];
  }
  for (; i < n; ++i) acc[0] += a[i] - a[i];
  T sum = 0;
  for (int64_t j = 0; j < K; ++j) sum += acc[j];
  return sum == 0;
}

template <typename T>
inline T dot(const T* __restrict__ a, const T* __restrict__ b, int64_t n) {
  T acc = 0;
#pragma omp simd reduction(+ : acc)
  for (int64_t j = 0; j < n; ++j) acc += a[j] * b[j];
  return acc;
}

// y (m) = A (m x n, row stride lda) v (+ y if accumulate)
template <typename T>
inline void mv(const T* __restrict__ A, const T* __restrict__ v, T* __restrict__ y, int64_t m,
               int64_t n, bool accumulate, int64_t lda = -1) {
  if (lda < 0) lda = n;
  for (int64_t i = 0; i < m; ++i) y[i] = (accumulate ? y[i] : T(0)) + dot(A + i * lda, v, n);
}

// Columns [j0, j0 + CW) of ``row_update``, summed over l in registers.
template <typename T, int64_t CW>
inline void row_update_chunk(T* x, const T* x0, const T* __restrict__ rows, int64_t rs,
                             const T* __restrict__ coef, int64_t cs, int64_t l0, int64_t l1,
                             int64_t j0, T sign, T scale) {
  T acc[CW];
#pragma omp simd
  for (int64_t j = 0; j < CW; ++j) acc[j] = 0;
  for (int64_t l = l0; l < l1; ++l) {
    const T a = coef[l * cs];
    const T* r = rows + l * rs + j0;
#pragma omp simd
    for (int64_t j = 0; j < CW; ++j) acc[j] += a * r[j];
  }
#pragma omp simd
  for (int64_t j = 0; j < CW; ++j) x[j0 + j] = scale * (x0[j0 + j] + sign * acc[j]);
}

// x (w) = scale (x0 + sign sum_{l in [l0, l1)} coef[l * cs] rows[l * rs .. + w]): a transposed
// matrix-vector product (``mtv_add``) or one step of a triangular solve.  Up to 3 vector
// registers of columns are summed in one pass over l, so that the FMA chains of different
// registers interleave (one pass per register waited on each FMA's latency: 4-6 % of the
// whole solve); the last columns element by element.  x may be x0; rows must not overlap x.
template <typename T>
inline void row_update(T* x, const T* x0, const T* __restrict__ rows,
                       int64_t rs, const T* __restrict__ coef, int64_t cs, int64_t l0, int64_t l1,
                       int64_t w, T sign, T scale) {
  constexpr int64_t W = 32 / sizeof(T);
  int64_t j0 = 0;
  for (; j0 + 3 * W <= w; j0 += 3 * W)
    row_update_chunk<T, 3 * W>(x, x0, rows, rs, coef, cs, l0, l1, j0, sign, scale);
  const int64_t c = (w - j0) / W;  // 0, 1 or 2 more registers
  if (c == 2)
    row_update_chunk<T, 2 * W>(x, x0, rows, rs, coef, cs, l0, l1, j0, sign, scale);
  else if (c == 1)
    row_update_chunk<T, W>(x, x0, rows, rs, coef, cs, l0, l1, j0, sign, scale);
  j0 += c * W;
  for (int64_t j = j0; j < w; ++j) {
    T acc = 0;
    for (int64_t l = l0; l < l1; ++l) acc += coef[l * cs] * rows[l * rs + j];
    x[j] = scale * (x0[j] + sign * acc);
  }
}

// y (n) += A^T v,  A (m x n, row stride lda)
template <typename T>
inline void mtv_add(const T* A, const T* v, T* y, int64_t m, int64_t n, int64_t lda = -1) {
  row_update(y, y, A, lda < 0 ? n : lda, v, int64_t(1), int64_t(0), m, n, T(1), T(1));
}

// One MR x W block of C = [C +] alpha op(A) B, accumulated in registers.
template <typename T, bool TransA, int64_t MR, int64_t W>
inline void gemm_block(int64_t i0, int64_t j0, int64_t k, T alpha, const T* __restrict__ A,
                       int64_t lda, const T* __restrict__ B, int64_t ldb, T* __restrict__ C,
                       int64_t ldc, bool accumulate) {
  T acc[MR][W] = {};
  for (int64_t l = 0; l < k; ++l) {
    const T* brow = B + l * ldb + j0;
    for (int64_t r = 0; r < MR; ++r) {
      const T a = TransA ? A[l * lda + i0 + r] : A[(i0 + r) * lda + l];
#pragma omp simd
      for (int64_t j = 0; j < W; ++j) acc[r][j] += a * brow[j];
    }
  }
  for (int64_t r = 0; r < MR; ++r) {
    T* crow = C + (i0 + r) * ldc + j0;
#pragma omp simd
    for (int64_t j = 0; j < W; ++j) crow[j] = (accumulate ? crow[j] : T(0)) + alpha * acc[r][j];
  }
}

// C (m x n, row stride ldc) = [C +] alpha op(A) B, op(A) = A (m x k, stride lda) or, with
// TransA, A^T for A (k x m).  Outputs are computed in register blocks of 4 rows by 64 and then
// 32 bytes of columns (8 and 4 doubles; the per-stage matrices are 12-24 wide: accumulating
// into memory rows instead makes every step wait for the previous store), the edges element by
// element.  Lower: only the blocks that touch the lower triangle (i >= j) are computed, for
// symmetric results.
template <typename T, bool TransA, bool Lower = false>
void gemm(int64_t m, int64_t n, int64_t k, T alpha, const T* __restrict__ A, int64_t lda,
          const T* __restrict__ B, int64_t ldb, T* __restrict__ C, int64_t ldc,
          bool accumulate) {
  constexpr int64_t MR = 4, W = 64 / sizeof(T), W2 = W / 2;
  auto edge = [&](int64_t r, int64_t j) {
    T acc = 0;
    for (int64_t l = 0; l < k; ++l)
      acc += (TransA ? A[l * lda + r] : A[r * lda + l]) * B[l * ldb + j];
    T* c = C + r * ldc + j;
    *c = (accumulate ? *c : T(0)) + alpha * acc;
  };
  const int64_t m_full = m - m % MR;
  for (int64_t i0 = 0; i0 < m_full; i0 += MR) {
    const int64_t j_end = Lower ? std::min(n, i0 + MR) : n;
    int64_t j0 = 0;
    for (; j0 + W <= j_end; j0 += W)
      gemm_block<T, TransA, MR, W>(i0, j0, k, alpha, A, lda, B, ldb, C, ldc, accumulate);
    for (; j0 + W2 <= j_end; j0 += W2)
      gemm_block<T, TransA, MR, W2>(i0, j0, k, alpha, A, lda, B, ldb, C, ldc, accumulate);
    for (int64_t r = i0; r < i0 + MR; ++r)
      for (int64_t j = j0; j < j_end; ++j) edge(r, j);
  }
  for (int64_t r = m_full; r < m; ++r)
    for (int64_t j = 0; j < (Lower ? std::min(n, r + 1) : n); ++j) edge(r, j);
}

// Largest alpha in (0, 1] with v + alpha dv >= 0 (``ipm.max_step_to_boundary``).
template <typename T>
T max_step(const T* __restrict__ v, const T* __restrict__ dv, int64_t n) {
  if (n == 0) return T(1);
  const T inf = std::numeric_limits<T>::infinity();
  // min over dv < 0 of -v / dv is -(max of v / dv): exact negations, NaN propagated.
  const T worst = reduce_max(dv, n, -inf, [&](T d, int64_t i) { return d < 0 ? v[i] / d : -inf; });
  return nmin(T(1), -worst);
}

// One robot's QP.  The stage sizes are compile-time constants where the template arguments
// are positive (``OcpIpm`` instantiates the sizes the library is built for, NMPC_STAGE_SIZES:
// with fixed loop bounds the compiler unrolls and vectorises the small products, 1.4x faster
// per iteration at the SRBD's 12 / 12 / 24), and run-time values otherwise.
template <typename T, int64_t NX = 0, int64_t NU = 0, int64_t NC = 0>
struct Problem {
  int64_t N, nx_, nu_, nc_;
  const T *Q, *S, *R, *q, *r, *A, *B, *b, *C, *D, *d, *x0;
  int64_t nx() const { return NX > 0 ? NX : nx_; }
  int64_t nu() const { return NU > 0 ? NU : nu_; }
  int64_t nc() const { return NC > 0 ? NC : nc_; }
  int64_t n() const { return nx() + nu(); }
};

template <typename T>
struct Iterate {
  std::vector<T> x, u, pi, lam, s;
  void resize(int64_t N, int64_t nx, int64_t nu, int64_t nc) {
    x.resize((N + 1) * nx); u.resize(N * nu); pi.resize(N * nx); lam.resize(N * nc);
    s.resize(N * nc);
  }
};

// Work arrays are kept per thread and reused across calls (resize keeps the capacity): fresh
// allocations of this size cost more in page faults than a whole IPM iteration.
template <typename T, typename Prob>
struct Solver {
  Prob p;
  // Stacked blocks: H (N, n, n), g (N, n), M (N, nx, n), G (N, nc, n).
  std::vector<T> H, g, M, G;
  // First column of G that can be nonzero: nx when C = 0 (no state constraints), else 0; the
  // products with G skip the zero block, exactly.
  int64_t g0 = 0;
  // First row and column of the barrier term G^T Sigma G (set per solve).
  int64_t barrier_lo = 0;
  // Nonzero columns [g_lo, g_hi) of each constraint row of G from column g0 on (N, nc); a zero
  // row has g_lo = g_hi.
  std::vector<int32_t> g_lo, g_hi;
  // Residuals of the current iterate: r_dyn (N, nx), r_c (N, nc), grad (N, n), grad_n (nx).
  std::vector<T> r_dyn, r_c, grad, grad_n;
  // Riccati factor: P (N+1, nx, nx), the Cholesky factors L (N, nu, nu) of Z_uu with their
  // reciprocal diagonals (N, nu), [K k] (N, nu, nx + 1); p (N+1, nx).
  std::vector<T> P, Lf, Ld, Kk, pv;
  // Work: step gradient (N, n), directions, scratch.
  std::vector<T> hg, dx, du, ds, dlam, ds_aff, dlam_aff, target, w;
  std::vector<T> PM, Z, zv, Y, tmp, Gs;

  void setup(const Prob& prob) {
    p = prob;
    const int64_t N = p.N, nx = p.nx(), nu = p.nu(), nc = p.nc(), n = p.n();
    H.resize(N * n * n); g.resize(N * n); M.resize(N * nx * n); G.resize(N * nc * n);
    for (int64_t k = 0; k < N; ++k) {
      T* Hk = &H[k * n * n];
      for (int64_t i = 0; i < nx; ++i)
        for (int64_t j = 0; j < nx; ++j) Hk[i * n + j] = p.Q[(k * nx + i) * nx + j];
      for (int64_t i = 0; i < nu; ++i)
        for (int64_t j = 0; j < nx; ++j) {
          const T sv = p.S[(k * nu + i) * nx + j];
          Hk[(nx + i) * n + j] = sv;
          Hk[j * n + nx + i] = sv;
        }
      for (int64_t i = 0; i < nu; ++i)
        for (int64_t j = 0; j < nu; ++j) Hk[(nx + i) * n + nx + j] = p.R[(k * nu + i) * nu + j];
      for (int64_t i = 0; i < nx; ++i) g[k * n + i] = p.q[k * nx + i];
      for (int64_t i = 0; i < nu; ++i) g[k * n + nx + i] = p.r[k * nu + i];
      for (int64_t i = 0; i < nx; ++i) {
        for (int64_t j = 0; j < nx; ++j) M[(k * nx + i) * n + j] = p.A[(k * nx + i) * nx + j];
        for (int64_t j = 0; j < nu; ++j) M[(k * nx + i) * n + nx + j] = p.B[(k * nx + i) * nu + j];
      }
      for (int64_t i = 0; i < nc; ++i) {
        for (int64_t j = 0; j < nx; ++j) G[(k * nc + i) * n + j] = p.C[(k * nc + i) * nx + j];
        for (int64_t j = 0; j < nu; ++j) G[(k * nc + i) * n + nx + j] = p.D[(k * nc + i) * nu + j];
      }
    }
    g0 = all_zero(p.C, N * nc * nx) ? nx : 0;
    g_lo.resize(N * nc); g_hi.resize(N * nc);
    for (int64_t j = 0; j < N * nc; ++j) {
      const T* row = &G[j * n];
      int64_t lo = g0, hi = n;
      while (lo < n && row[lo] == T(0)) ++lo;
      while (hi > lo && row[hi - 1] == T(0)) --hi;
      g_lo[j] = static_cast<int32_t>(lo);
      g_hi[j] = static_cast<int32_t>(hi);
    }
    r_dyn.resize(N * nx); r_c.resize(N * nc); grad.resize(N * n); grad_n.resize(nx);
    // L's upper triangle is never read (no zero fill).
    P.resize((N + 1) * nx * nx); Lf.resize(N * nu * nu); Ld.resize(N * nu);
    Kk.resize(N * nu * (nx + 1));
    pv.resize((N + 1) * nx);
    hg.resize(N * n); dx.resize((N + 1) * nx); du.resize(N * nu);
    ds.resize(N * nc); dlam.resize(N * nc); ds_aff.resize(N * nc); dlam_aff.resize(N * nc);
    target.resize(N * nc); w.resize(N * nc);
    PM.resize(nx * n); Z.resize(n * n); zv.resize(n); Y.resize(nu * (nx + 1));
    tmp.resize(std::max(n, nx) + 1); Gs.resize(nc * n);
  }

  // ``ipm._measure``: residuals of ``it``, its costates written into it.pi, and the statistics
  // (primal, dual, complementarity).
  void measure(Iterate<T>& it, T stats[3]) {
    const int64_t N = p.N, nx = p.nx(), nu = p.nu(), nc = p.nc(), n = p.n();
    T* z = tmp.data();
    T primal = 0, comp = 0;
    for (int64_t k = 0; k < N; ++k) {
      for (int64_t i = 0; i < nx; ++i) z[i] = it.x[k * nx + i];
      for (int64_t i = 0; i < nu; ++i) z[nx + i] = it.u[k * nu + i];
      T* rd = &r_dyn[k * nx];
      for (int64_t i = 0; i < nx; ++i) rd[i] = p.b[k * nx + i] - it.x[(k + 1) * nx + i];
      mv(&M[k * nx * n], z, rd, nx, n, true);
      T* rc = &r_c[k * nc];
      for (int64_t i = 0; i < nc; ++i) rc[i] = p.d[k * nc + i] - it.s[k * nc + i];
      mv(&G[k * nc * n] + g0, z + g0, rc, nc, n - g0, true, n);
      // H is symmetric: H z = H^T z.
      T* gr = &grad[k * n];
      std::copy(&g[k * n], &g[k * n] + n, gr);
      mtv_add(&H[k * n * n], z, gr, n, n);
    }
    primal = amax_abs(r_dyn.data(), N * nx);
    if (N * nc) {
      primal = nmax(primal, amax_abs(r_c.data(), N * nc));
      const T* lam = it.lam.data();
      comp = reduce_max(it.s.data(), N * nc, T(0), [&](T sv, int64_t i) { return sv * lam[i]; });
    }
    const T* QN = p.Q + N * nx * nx;
    mv(QN, &it.x[N * nx], grad_n.data(), nx, nx, false);
    for (int64_t i = 0; i < nx; ++i) grad_n[i] += p.q[N * nx + i];
    // Costates: pi_{N-1} = grad_n, pi_{k-1} = grad_x,k - C_k^T lam_k + A_k^T pi_k.
    for (int64_t i = 0; i < nx; ++i) it.pi[(N - 1) * nx + i] = grad_n[i];
    for (int64_t k = N - 1; k >= 1; --k) {
      T* out = &it.pi[(k - 1) * nx];
      for (int64_t i = 0; i < nx; ++i) out[i] = grad[k * n + i];
      if (g0 == 0)
        row_update(out, out, p.C + k * nc * nx, nx, &it.lam[k * nc], int64_t(1), int64_t(0), nc,
                   nx, T(-1), T(1));
      mtv_add(p.A + k * nx * nx, &it.pi[k * nx], out, nx, nx);
    }
    // Stationarity in u: grad_u + B^T pi - D^T lam.
    T dual = 0;
    T* su = tmp.data();
    for (int64_t k = 0; k < N; ++k) {
      for (int64_t i = 0; i < nu; ++i) su[i] = grad[k * n + nx + i];
      mtv_add(p.B + k * nx * nu, &it.pi[k * nx], su, nx, nu);
      row_update(su, su, p.D + k * nc * nu, nu, &it.lam[k * nc], int64_t(1), int64_t(0), nc, nu,
                 T(-1), T(1));
      for (int64_t i = 0; i < nu; ++i) dual = nmax(dual, std::abs(su[i]));
    }
    stats[0] = primal;
    stats[1] = dual;
    stats[2] = comp;
  }

  // hg = grad + G^T ((lam r_c - target) / s)   (``step_gradient``; target nullptr means 0).
  void step_gradient(const Iterate<T>& it, const T* tgt) {
    const int64_t N = p.N, nc = p.nc(), n = p.n();
    for (int64_t k = 0; k < N; ++k) {
      T* wk = &w[k * nc];
      for (int64_t c = 0; c < nc; ++c) {
        const int64_t j = k * nc + c;
        wk[c] = (it.lam[j] * r_c[j] - (tgt ? tgt[j] : T(0))) / it.s[j];
      }
      std::copy(&grad[k * n], &grad[k * n] + g0, &hg[k * n]);
      row_update(&hg[k * n] + g0, &grad[k * n] + g0, &G[k * nc * n] + g0, n, wk, int64_t(1),
                 int64_t(0), nc, n - g0, T(1), T(1));
    }
  }

  // ``riccati.factorize`` on (H~, hg, Q_N, grad_n, M, r_dyn): P, L_inv, [K k] and p, with
  // H~_k = H_k + G_k^T diag(lam_k / s_k) G_k (from row and column ``barrier_lo`` on) formed in
  // Z stage by stage.
  void factorize(const Iterate<T>& it) {
    const int64_t N = p.N, nx = p.nx(), nu = p.nu(), n = p.n(), w1 = nx + 1;
    const T* QN = p.Q + N * nx * nx;
    std::copy(QN, QN + nx * nx, &P[N * nx * nx]);
    std::copy(grad_n.begin(), grad_n.end(), &pv[N * nx]);
    T* Pb = tmp.data();
    for (int64_t k = N - 1; k >= 0; --k) {
      const T* Pn = &P[(k + 1) * nx * nx];
      const T* pn = &pv[(k + 1) * nx];
      const T* Mk = &M[k * nx * n];
      // Z = H~_k + M_k^T (P M_k), lower triangle (all that is read below; the upper triangle
      // of Z is left stale).
      gemm<T, false>(nx, n, nx, T(1), Pn, nx, Mk, n, PM.data(), n, false);
      const T* Hk = &H[k * n * n];
      std::copy(Hk, Hk + n * n, Z.begin());
      const int64_t lo = barrier_lo, nc = p.nc();
      if (nc && lo < n) {
        // Each row adds sig_c g_c g_c^T on its nonzero columns only.  Where the rows are
        // sparse (one foot's friction pyramid acts on that foot's 3 forces) their rank-1
        // updates are a few multiply-adds each; dense rows go through one product.
        int64_t sparse_cost = 0;
        for (int64_t c = 0; c < nc; ++c) {
          const int64_t w = g_hi[k * nc + c] - std::max<int64_t>(g_lo[k * nc + c], lo);
          sparse_cost += w > 0 ? w * (w + 1) : 0;
        }
        if (4 * sparse_cost <= nc * (n - lo) * (n - lo + 1)) {
          for (int64_t c = 0; c < nc; ++c) {
            const int64_t j = k * nc + c;
            const int64_t a0 = std::max<int64_t>(g_lo[j], lo), a1 = g_hi[j];
            const T sig = it.lam[j] / it.s[j];
            const T* __restrict__ gr = &G[j * n];
            for (int64_t a = a0; a < a1; ++a) {
              const T f = sig * gr[a];
              T* __restrict__ zr = &Z[a * n];
              for (int64_t b = a0; b <= a; ++b) zr[b] += f * gr[b];
            }
          }
        } else {
          for (int64_t c = 0; c < nc; ++c) {
            const int64_t j = k * nc + c;
            const T sig = it.lam[j] / it.s[j];
            for (int64_t a = lo; a < n; ++a) Gs[c * n + a] = sig * G[j * n + a];
          }
          gemm<T, true, true>(n - lo, n - lo, nc, T(1), &G[k * nc * n + lo], n, Gs.data() + lo,
                              n, &Z[lo * n + lo], n, true);
        }
      }
      gemm<T, true, true>(n, n, nx, T(1), Mk, n, PM.data(), n, Z.data(), n, true);
      // z = h_k + M_k^T (P b_k + p)
      mv(Pn, &r_dyn[k * nx], Pb, nx, nx, false);
      for (int64_t i = 0; i < nx; ++i) Pb[i] += pn[i];
      for (int64_t i = 0; i < n; ++i) zv[i] = hg[k * n + i];
      mtv_add(Mk, Pb, zv.data(), nx, n);
      // Z_uu = L L^T (Cholesky of the lower triangle, with the reciprocal diagonal kept) and
      // Y = L^{-1} [Z_ux z_u] (nu x (nx + 1)) in one right-looking pass: once column j of L is
      // scaled, row j of Y is final, and every later row i takes the rank-1 updates of its L
      // part and of its Y part (contiguous rows, independent of each other).  A non-positive
      // pivot makes the factor NaN, as jnp.linalg.cholesky does.
      T* Lk = &Lf[k * nu * nu];
      T* dk = &Ld[k * nu];
      for (int64_t i = 0; i < nu; ++i) {
        std::copy(&Z[(nx + i) * n + nx], &Z[(nx + i) * n + nx] + i + 1, Lk + i * nu);
        std::copy(&Z[(nx + i) * n], &Z[(nx + i) * n] + nx, &Y[i * w1]);
        Y[i * w1 + nx] = zv[nx + i];
      }
      bool pd = true;
      T* col = tmp.data();
      for (int64_t j = 0; j < nu; ++j) {
        const T a = Lk[j * nu + j];
        if (!(a > 0)) { pd = false; break; }
        const T d = std::sqrt(a);
        Lk[j * nu + j] = d;
        const T inv = T(1) / d;
        dk[j] = inv;
        T* __restrict__ yj = &Y[j * w1];
#pragma omp simd
        for (int64_t c = 0; c < w1; ++c) yj[c] *= inv;
        for (int64_t i = j + 1; i < nu; ++i) col[i] = Lk[i * nu + j] *= inv;
        for (int64_t i = j + 1; i < nu; ++i) {
          const T c = col[i];
          T* __restrict__ row = Lk + i * nu;
#pragma omp simd
          for (int64_t m = j + 1; m <= i; ++m) row[m] -= c * col[m];
          T* __restrict__ yi = &Y[i * w1];
#pragma omp simd
          for (int64_t m = 0; m < w1; ++m) yi[m] -= c * yj[m];
        }
      }
      if (!pd) {
        std::fill(Lk, Lk + nu * nu, std::numeric_limits<T>::quiet_NaN());
        std::fill(dk, dk + nu, std::numeric_limits<T>::quiet_NaN());
        std::fill(Y.begin(), Y.begin() + nu * w1, std::numeric_limits<T>::quiet_NaN());
      }
      // [K k] = -L^{-T} Y, right-looking from the last row: row i is final once scaled, and
      // takes away L_im times itself from every earlier row m (row i of L is contiguous).
      T* Kb = &Kk[k * nu * w1];
      for (int64_t i = 0; i < nu * w1; ++i) Kb[i] = -Y[i];
      for (int64_t i = nu - 1; i >= 0; --i) {
        T* __restrict__ ki = Kb + i * w1;
        const T inv = dk[i];
#pragma omp simd
        for (int64_t c = 0; c < w1; ++c) ki[c] *= inv;
        const T* li = Lk + i * nu;
        for (int64_t m = 0; m < i; ++m) {
          const T l = li[m];
          T* __restrict__ km = Kb + m * w1;
#pragma omp simd
          for (int64_t c = 0; c < w1; ++c) km[c] -= l * ki[c];
        }
      }
      // P = Z_xx - Y_x^T Y_x from its lower triangle, p = z_x - Y_x^T y.
      T* Pk = &P[k * nx * nx];
      T* pk = &pv[k * nx];
      for (int64_t i = 0; i < nx; ++i) std::copy(&Z[i * n], &Z[i * n] + nx, Pk + i * nx);
      gemm<T, true, true>(nx, nx, nu, T(-1), Y.data(), w1, Y.data(), w1, Pk, nx, true);
      for (int64_t i = 0; i < nx; ++i)
        for (int64_t j = 0; j < i; ++j) Pk[j * nx + i] = Pk[i * nx + j];
      row_update(pk, zv.data(), Y.data(), w1, &Y[nx], w1, int64_t(0), nu, nx, T(-1), T(1));
    }
  }

  // ``riccati.solve_vector`` for the gradient hg (q_N = grad_n, b = r_dyn), reusing the factor:
  // new p and the feed-forward column k of [K k].
  void solve_vector() {
    const int64_t N = p.N, nx = p.nx(), nu = p.nu(), n = p.n(), w1 = nx + 1;
    std::copy(grad_n.begin(), grad_n.end(), &pv[N * nx]);
    T* Pb = tmp.data();
    T* y = Y.data();
    for (int64_t k = N - 1; k >= 0; --k) {
      const T* Pn = &P[(k + 1) * nx * nx];
      mv(Pn, &r_dyn[k * nx], Pb, nx, nx, false);
      for (int64_t i = 0; i < nx; ++i) Pb[i] += pv[(k + 1) * nx + i];
      for (int64_t i = 0; i < n; ++i) zv[i] = hg[k * n + i];
      mtv_add(&M[k * nx * n], Pb, zv.data(), nx, n);
      // p = z_x + K^T z_u
      T* pk = &pv[k * nx];
      T* Kb = &Kk[k * nu * w1];
      for (int64_t i = 0; i < nx; ++i) pk[i] = zv[i];
      for (int64_t l = 0; l < nu; ++l) {
        const T a = zv[nx + l];
        for (int64_t i = 0; i < nx; ++i) pk[i] += a * Kb[l * w1 + i];
      }
      // k = -L^{-T} (L^{-1} z_u)
      const T* Lk = &Lf[k * nu * nu];
      const T* dk = &Ld[k * nu];
      for (int64_t i = 0; i < nu; ++i) y[i] = (zv[nx + i] - dot(Lk + i * nu, y, i)) * dk[i];
      for (int64_t i = nu - 1; i >= 0; --i) {
        T acc = y[i];
        for (int64_t l = i + 1; l < nu; ++l) acc += Lk[l * nu + i] * Kb[l * w1 + nx];
        Kb[i * w1 + nx] = -acc * dk[i];
      }
    }
  }

  // ``riccati.forward`` from dx_0 = 0, then ``slack_step``: dx, du, ds, dlam for ``tgt``.
  void forward_and_slacks(const Iterate<T>& it, const T* tgt, T* ds_out, T* dlam_out) {
    const int64_t N = p.N, nx = p.nx(), nu = p.nu(), nc = p.nc(), n = p.n();
    std::fill(dx.begin(), dx.begin() + nx, T(0));
    T* z = tmp.data();
    for (int64_t k = 0; k < N; ++k) {
      T* uk = &du[k * nu];
      const T* Kb = &Kk[k * nu * (nx + 1)];
      for (int64_t i = 0; i < nu; ++i)
        uk[i] = dot(Kb + i * (nx + 1), &dx[k * nx], nx) + Kb[i * (nx + 1) + nx];
      for (int64_t i = 0; i < nx; ++i) z[i] = dx[k * nx + i];
      for (int64_t i = 0; i < nu; ++i) z[nx + i] = uk[i];
      T* xn = &dx[(k + 1) * nx];
      std::copy(&r_dyn[k * nx], &r_dyn[k * nx] + nx, xn);
      mv(&M[k * nx * n], z, xn, nx, n, true);
      // ds = G dz + r_c;  dlam = (target - s lam - lam ds) / s
      std::copy(&r_c[k * nc], &r_c[k * nc] + nc, &ds_out[k * nc]);
      mv(&G[k * nc * n] + g0, z + g0, &ds_out[k * nc], nc, n - g0, true, n);
      for (int64_t c = 0; c < nc; ++c) {
        const int64_t j = k * nc + c;
        const T dsj = ds_out[j];
        ds_out[j] = dsj;
        dlam_out[j] = ((tgt ? tgt[j] : T(0)) - it.s[j] * it.lam[j] - it.lam[j] * dsj) / it.s[j];
      }
    }
  }
};

struct Options {
  int64_t max_iterations;
  double tol, tau, floor, threshold;
  bool state_constraints, warm;
};

template <typename T, typename Prob>
void solve_one(const Prob& p, const T* ws_x, const T* ws_u, const T* ws_pi,
               const T* ws_lam, const T* ws_s, const Options& o, T* out_x, T* out_u, T* out_pi,
               T* out_lam, T* out_s, int32_t* out_status, int32_t* out_iterations,
               T* out_stats) {
  const int64_t N = p.N, nx = p.nx(), nu = p.nu(), nc = p.nc(), n = p.n();
  const int64_t nct = N * nc;
  const T tol = static_cast<T>(o.tol), tau = static_cast<T>(o.tau);
  // ``_scales``
  const T primal_scale =
      nmax(T(1), nmax(nmax(amax_abs(p.b, N * nx), amax_abs(p.d, nct)), amax_abs(p.x0, nx)));
  const T dual_scale = nmax(T(1), nmax(amax_abs(p.q, (N + 1) * nx), amax_abs(p.r, N * nu)));
  const T mu_scale = nmax(primal_scale, dual_scale);
  const T denom = static_cast<T>(std::max<int64_t>(nct, 1));

  static thread_local Solver<T, Prob> sv;
  sv.setup(p);
  bool data_ok = all_finite(p.Q, (N + 1) * nx * nx) && all_finite(p.S, N * nu * nx) &&
                 all_finite(p.R, N * nu * nu) && all_finite(p.q, (N + 1) * nx) &&
                 all_finite(p.r, N * nu) && all_finite(p.A, N * nx * nx) &&
                 all_finite(p.B, N * nx * nu) && all_finite(p.b, N * nx) &&
                 all_finite(p.C, N * nc * nx) && all_finite(p.D, N * nc * nu) &&
                 all_finite(p.d, nct) && all_finite(p.x0, nx);
  if (o.warm)
    data_ok = data_ok && all_finite(ws_x, (N + 1) * nx) && all_finite(ws_u, N * nu) &&
              all_finite(ws_pi, N * nx) && all_finite(ws_lam, nct) && all_finite(ws_s, nct);

  // ``initial_iterate``
  static thread_local Iterate<T> it, nw;
  it.resize(N, nx, nu, nc);
  nw.resize(N, nx, nu, nc);
  if (!o.warm) {
    std::fill(it.x.begin(), it.x.end(), T(0));
    std::copy(p.x0, p.x0 + nx, it.x.begin());
    std::fill(it.u.begin(), it.u.end(), T(0));
    std::fill(it.pi.begin(), it.pi.end(), T(0));
    std::fill(it.lam.begin(), it.lam.end(), T(1));
  } else {
    std::copy(ws_x, ws_x + (N + 1) * nx, it.x.begin());
    std::copy(p.x0, p.x0 + nx, it.x.begin());
    std::copy(ws_u, ws_u + N * nu, it.u.begin());
    std::copy(ws_pi, ws_pi + N * nx, it.pi.begin());
    const T lam_floor = static_cast<T>(o.floor) * dual_scale;
    for (int64_t i = 0; i < nct; ++i) it.lam[i] = nmax(ws_lam[i], lam_floor);
  }
  {
    const T s_floor = static_cast<T>(o.floor) * primal_scale;
    for (int64_t k = 0; k < N; ++k)
      for (int64_t c = 0; c < nc; ++c) {
        const int64_t j = k * nc + c;
        T acc = p.d[j];
        const T* crow = p.C + j * nx;
        const T* drow = p.D + j * nu;
        T cx = 0, du = 0;
        for (int64_t i = 0; i < nx; ++i) cx += crow[i] * it.x[k * nx + i];
        for (int64_t i = 0; i < nu; ++i) du += drow[i] * it.u[k * nu + i];
        acc = cx + du + acc;
        it.s[j] = o.warm ? nmax(nmax(acc, ws_s[j]), s_floor) : nmax(acc, T(1));
      }
  }
  if (!data_ok) {
    for (auto* v : {&it.x, &it.u, &it.pi, &it.lam, &it.s}) std::fill(v->begin(), v->end(), T(0));
  }

  auto converged = [&](const T st[3]) {
    return st[0] <= tol * primal_scale && st[1] <= tol * dual_scale && st[2] <= tol * mu_scale;
  };

  T stats[3];
  sv.measure(it, stats);
  if (!data_ok) std::fill(it.pi.begin(), it.pi.end(), T(0));
  int32_t status = !data_ok ? kNonfinite : (converged(stats) ? kSuccess : kRunning);
  int32_t k_it = 0;
  // The barrier Hessian H~ = H + G^T Sigma G is formed stage by stage inside ``factorize``, from
  // row and column ``barrier_lo`` on (the inputs block only without state constraints).
  sv.barrier_lo = std::max<int64_t>(o.state_constraints ? 0 : nx, sv.g0);
  while (status == kRunning) {
    T mu = 0;
    for (int64_t i = 0; i < nct; ++i) mu += it.s[i] * it.lam[i];
    mu /= denom;

    // Predictor (target 0), the factorisation fused with its vector pass.
    sv.step_gradient(it, nullptr);
    sv.factorize(it);
    sv.forward_and_slacks(it, nullptr, sv.ds_aff.data(), sv.dlam_aff.data());
    const T alpha_aff = nmin(max_step(it.s.data(), sv.ds_aff.data(), nct),
                             max_step(it.lam.data(), sv.dlam_aff.data(), nct));
    T mu_aff = 0;
    for (int64_t i = 0; i < nct; ++i)
      mu_aff += (it.s[i] + alpha_aff * sv.ds_aff[i]) * (it.lam[i] + alpha_aff * sv.dlam_aff[i]);
    mu_aff /= denom;
    T ratio = mu_aff / nmax(mu, std::numeric_limits<T>::min());
    T sigma = ratio * ratio * ratio;
    if (!std::isnan(sigma)) sigma = std::min(T(1), std::max(T(0), sigma));

    // Corrector: same factorisation.
    const T mu_target = nmax(sigma * mu, static_cast<T>(0.1 * o.tol) * mu_scale);
    for (int64_t i = 0; i < nct; ++i) sv.target[i] = mu_target - sv.ds_aff[i] * sv.dlam_aff[i];
    sv.step_gradient(it, sv.target.data());
    sv.solve_vector();
    sv.forward_and_slacks(it, sv.target.data(), sv.ds.data(), sv.dlam.data());
    const T alpha = nmin(T(1), tau * nmin(max_step(it.s.data(), sv.ds.data(), nct),
                                          max_step(it.lam.data(), sv.dlam.data(), nct)));

    for (int64_t i = 0; i < (N + 1) * nx; ++i) nw.x[i] = it.x[i] + alpha * sv.dx[i];
    for (int64_t i = 0; i < N * nu; ++i) nw.u[i] = it.u[i] + alpha * sv.du[i];
    nw.pi = it.pi;
    for (int64_t i = 0; i < nct; ++i) {
      nw.lam[i] = it.lam[i] + alpha * sv.dlam[i];
      nw.s[i] = it.s[i] + alpha * sv.ds[i];
    }
    const bool factor_ok = all_finite(sv.Ld.data(), N * nu);
    const bool new_ok = all_finite(nw.x.data(), nw.x.size()) &&
                        all_finite(nw.u.data(), nw.u.size()) &&
                        all_finite(nw.pi.data(), nw.pi.size()) &&
                        all_finite(nw.lam.data(), nw.lam.size()) &&
                        all_finite(nw.s.data(), nw.s.size());
    bool diverged = false;
    if (nct) {
      auto id = [](T v, int64_t) { return v; };
      const T lmax = reduce_max(nw.lam.data(), nct, -std::numeric_limits<T>::infinity(), id);
      const T smax = reduce_max(nw.s.data(), nct, -std::numeric_limits<T>::infinity(), id);
      diverged = (lmax > static_cast<T>(o.threshold) * dual_scale) ||
                 (smax > static_cast<T>(o.threshold) * primal_scale);
    }
    const int32_t fail = !factor_ok ? kNotPositiveDefinite
                         : !new_ok  ? kNonfinite
                         : diverged ? kInfeasible
                                    : kRunning;
    if (fail == kRunning) std::swap(it, nw);
    sv.measure(it, stats);
    ++k_it;
    status = fail != kRunning      ? fail
             : converged(stats)    ? kSuccess
             : k_it >= o.max_iterations ? kMaxIterations
                                        : kRunning;
  }
  std::copy(it.x.begin(), it.x.end(), out_x);
  std::copy(it.u.begin(), it.u.end(), out_u);
  std::copy(it.pi.begin(), it.pi.end(), out_pi);
  std::copy(it.lam.begin(), it.lam.end(), out_lam);
  std::copy(it.s.begin(), it.s.end(), out_s);
  *out_status = status;
  *out_iterations = k_it;
  std::copy(stats, stats + 3, out_stats);
}

template <ffi::DataType DT>
ffi::Error OcpIpm(ffi::Buffer<DT> Q, ffi::Buffer<DT> S, ffi::Buffer<DT> R, ffi::Buffer<DT> q,
                  ffi::Buffer<DT> r, ffi::Buffer<DT> A, ffi::Buffer<DT> B, ffi::Buffer<DT> b,
                  ffi::Buffer<DT> C, ffi::Buffer<DT> D, ffi::Buffer<DT> d, ffi::Buffer<DT> x0,
                  ffi::Buffer<DT> wx, ffi::Buffer<DT> wu, ffi::Buffer<DT> wpi,
                  ffi::Buffer<DT> wlam, ffi::Buffer<DT> ws,
                  ffi::ResultBuffer<DT> ox, ffi::ResultBuffer<DT> ou, ffi::ResultBuffer<DT> opi,
                  ffi::ResultBuffer<DT> olam, ffi::ResultBuffer<DT> os,
                  ffi::ResultBuffer<ffi::S32> ostatus, ffi::ResultBuffer<ffi::S32> oits,
                  ffi::ResultBuffer<DT> ostats, int64_t max_iterations, double tol, double tau,
                  double warm_start_floor, double infeasibility_threshold,
                  int64_t state_constraints, int64_t warm, ffi::ThreadPool pool) {
  using T = ffi::NativeType<DT>;
  auto qd = Q.dimensions();
  auto rd = R.dimensions();
  auto dd = d.dimensions();
  if (qd.size() < 3 || rd.size() < 3 || dd.size() < 2)
    return ffi::Error::InvalidArgument("ocp_ipm: Q, R need rank >= 3 and d rank >= 2");
  const int64_t nx = qd[qd.size() - 1];
  const int64_t N = qd[qd.size() - 3] - 1;
  const int64_t nu = rd[rd.size() - 1];
  const int64_t nc = dd[dd.size() - 1];
  const int64_t per = (N + 1) * nx * nx;
  const int64_t batch = per ? static_cast<int64_t>(Q.element_count()) / per : 0;
  if (batch * per != static_cast<int64_t>(Q.element_count()) ||
      static_cast<int64_t>(x0.element_count()) != batch * nx)
    return ffi::Error::InvalidArgument("ocp_ipm: inconsistent batch dimensions");
  Options o{max_iterations, tol, tau, warm_start_floor, infeasibility_threshold,
            state_constraints != 0, warm != 0};
  // solve(i, prototype): robot i, with the stage sizes of ``prototype``'s type.
  auto solve = [&](int64_t i, auto p) {
    p.Q = Q.typed_data() + i * per;
    p.S = S.typed_data() + i * N * nu * nx;
    p.R = R.typed_data() + i * N * nu * nu;
    p.q = q.typed_data() + i * (N + 1) * nx;
    p.r = r.typed_data() + i * N * nu;
    p.A = A.typed_data() + i * N * nx * nx;
    p.B = B.typed_data() + i * N * nx * nu;
    p.b = b.typed_data() + i * N * nx;
    p.C = C.typed_data() + i * N * nc * nx;
    p.D = D.typed_data() + i * N * nc * nu;
    p.d = d.typed_data() + i * N * nc;
    p.x0 = x0.typed_data() + i * nx;
    solve_one<T>(p, wx.typed_data() + i * (N + 1) * nx, wu.typed_data() + i * N * nu,
                 wpi.typed_data() + i * N * nx, wlam.typed_data() + i * N * nc,
                 ws.typed_data() + i * N * nc, o, ox->typed_data() + i * (N + 1) * nx,
                 ou->typed_data() + i * N * nu, opi->typed_data() + i * N * nx,
                 olam->typed_data() + i * N * nc, os->typed_data() + i * N * nc,
                 ostatus->typed_data() + i, oits->typed_data() + i,
                 ostats->typed_data() + i * 3);
  };
  // The stage sizes this library is specialised for (NMPC_STAGE_SIZES, set by the build: the
  // SRBD's), any other sizes by the run-time-size code.
#ifdef NMPC_STAGE_SIZES
  constexpr int64_t kSizes[3] = {NMPC_STAGE_SIZES};
  if (nx == kSizes[0] && nu == kSizes[1] && nc == kSizes[2]) {
    using Fixed = Problem<T, kSizes[0], kSizes[1], kSizes[2]>;
    parallel_for(pool, batch, [&](int64_t i) { solve(i, Fixed{N, nx, nu, nc}); });
    return ffi::Error::Success();
  }
#endif
  parallel_for(pool, batch, [&](int64_t i) { solve(i, Problem<T>{N, nx, nu, nc}); });
  return ffi::Error::Success();
}

}  // namespace

#define NMPC_BIND(DT)                                                                     \
  ffi::Ffi::Bind()                                                                        \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()               \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()               \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()               \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()               \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()               \
      .Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>()                                      \
      .Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>()               \
      .Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>().Ret<ffi::Buffer<ffi::S32>>()         \
      .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<DT>>()                                \
      .Attr<int64_t>("max_iterations").Attr<double>("tol").Attr<double>("tau")            \
      .Attr<double>("warm_start_floor").Attr<double>("infeasibility_threshold")           \
      .Attr<int64_t>("state_constraints").Attr<int64_t>("warm")                            \
      .Ctx<ffi::ThreadPool>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(NmpcOcpIpmF64, OcpIpm<ffi::F64>, NMPC_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(NmpcOcpIpmF32, OcpIpm<ffi::F32>, NMPC_BIND(ffi::F32));
