// Batched dense linear solves a x = b of small size (the implicit midpoint rule's 12 x 12 Newton
// matrices) as one XLA FFI CPU kernel.
//
// Why: for a batch of tiny systems XLA's CPU backend calls LAPACK's getrf per matrix, turns the
// pivots into a permutation in a 12-trip while loop, and calls the triangular solves: for the
// 50 stages of one robot about 0.3 ms of the 0.9 ms linearisation on one core, where the
// arithmetic takes microseconds.  Here each system is one Gaussian elimination with partial
// pivoting on [a | b] (LAPACK's getrf pivot rule: the first row of largest |a_ij| in the
// column), then back substitution; the loops over the right-hand sides are contiguous.
//
// Layout, row-major: a (batch..., n, n), b (batch..., n, k), x (batch..., n, k).  Leading batch
// dimensions (jax.vmap, vmap_method="broadcast_all") are looped over, in chunks over XLA's CPU
// thread pool for large batches.  A singular matrix gives inf / NaN, as LAPACK's solve does.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "parallel_for.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// x = a^{-1} b for one system; w: work space of n * (n + k).  N0, K0 > 0 make n, k
// compile-time constants (the loops unrolled and vectorised), 0 leaves them run-time sizes.
template <typename T, int64_t N0 = 0, int64_t K0 = 0>
void solve_one(const T* __restrict__ a, const T* __restrict__ b, T* __restrict__ x,
               int64_t n_rt, int64_t k_rt, T* __restrict__ w) {
  const int64_t n = N0 ? N0 : n_rt;
  const int64_t k = K0 ? K0 : k_rt;
  const int64_t m = n + k;
  for (int64_t i = 0; i < n; ++i) {
    std::copy(a + i * n, a + (i + 1) * n, w + i * m);
    std::copy(b + i * k, b + (i + 1) * k, w + i * m + n);
  }
  for (int64_t j = 0; j < n; ++j) {
    int64_t p = j;
    T best = std::abs(w[j * m + j]);
    for (int64_t i = j + 1; i < n; ++i) {  // branch-free: the first row of largest |w_ij|
      const T v = std::abs(w[i * m + j]);
      const bool more = v > best;
      best = more ? v : best;
      p = more ? i : p;
    }
    if (p != j) {
      T* __restrict__ rp = w + p * m;
      T* __restrict__ rj = w + j * m;
#pragma omp simd
      for (int64_t c = j; c < m; ++c) {
        const T t = rj[c];
        rj[c] = rp[c];
        rp[c] = t;
      }
    }
    const T* __restrict__ rj = w + j * m;
    const T inv = T(1) / rj[j];
    for (int64_t i = j + 1; i < n; ++i) {
      T* __restrict__ ri = w + i * m;
      const T l = ri[j] * inv;
#pragma omp simd
      for (int64_t c = j + 1; c < m; ++c) ri[c] -= l * rj[c];
    }
  }
  for (int64_t i = n - 1; i >= 0; --i) {
    T* __restrict__ xi = x + i * k;
    const T* __restrict__ ri = w + i * m;
#pragma omp simd
    for (int64_t c = 0; c < k; ++c) xi[c] = ri[n + c];
    for (int64_t l = i + 1; l < n; ++l) {
      const T f = ri[l];
      const T* __restrict__ xl = x + l * k;
#pragma omp simd
      for (int64_t c = 0; c < k; ++c) xi[c] -= f * xl[c];
    }
    const T inv = T(1) / ri[i];
#pragma omp simd
    for (int64_t c = 0; c < k; ++c) xi[c] *= inv;
  }
}

template <ffi::DataType DT>
ffi::Error DenseSolve(ffi::Buffer<DT> a, ffi::Buffer<DT> b, ffi::ResultBuffer<DT> x,
                      ffi::ThreadPool pool) {
  using T = ffi::NativeType<DT>;
  auto ad = a.dimensions();
  auto bd = b.dimensions();
  if (ad.size() < 2 || bd.size() < 2 || ad.size() != bd.size())
    return ffi::Error::InvalidArgument("dense_solve: a, b need equal ranks >= 2");
  const int64_t n = ad[ad.size() - 1];
  const int64_t k = bd[bd.size() - 1];
  if (ad[ad.size() - 2] != n || bd[bd.size() - 2] != n)
    return ffi::Error::InvalidArgument("dense_solve: a must be (..., n, n) and b (..., n, k)");
  const int64_t batch = n ? static_cast<int64_t>(a.element_count()) / (n * n) : 0;
  if (static_cast<int64_t>(b.element_count()) != batch * n * k)
    return ffi::Error::InvalidArgument("dense_solve: inconsistent batch dimensions");
  // About 64 systems per task: below that a pool task costs more than its work.
  const int64_t per_chunk = 64;
  const int64_t chunks = (batch + per_chunk - 1) / per_chunk;
  const T* ap = a.typed_data();
  const T* bp = b.typed_data();
  T* xp = x->typed_data();
  auto run = [&](auto kernel) {
    nmpc_native::parallel_for(pool, chunks, [&](int64_t c) {
      std::vector<T> w(n * (n + k));
      const int64_t end = std::min(batch, (c + 1) * per_chunk);
      for (int64_t i = c * per_chunk; i < end; ++i)
        kernel(ap + i * n * n, bp + i * n * k, xp + i * n * k, n, k, w.data());
    });
  };
  // The sizes of the SRBD's solves as constants (NMPC_STAGE_SIZES, set by the build): the
  // Newton matrix n = nx with k = 1 (a tangent), nx (the inverse) or nx + nu (A and B).
#ifdef NMPC_STAGE_SIZES
  constexpr int64_t kSizes[3] = {NMPC_STAGE_SIZES};
  constexpr int64_t kN = kSizes[0], kAB = kSizes[0] + kSizes[1];
  if (n == kN && k == 1) return run(solve_one<T, kN, 1>), ffi::Error::Success();
  if (n == kN && k == kN) return run(solve_one<T, kN, kN>), ffi::Error::Success();
  if (n == kN && k == kAB) return run(solve_one<T, kN, kAB>), ffi::Error::Success();
#endif
  run(solve_one<T>);
  return ffi::Error::Success();
}

}  // namespace

#define NMPC_DENSE_BIND(DT)                                                                 \
  ffi::Ffi::Bind().Arg<ffi::Buffer<DT>>().Arg<ffi::Buffer<DT>>().Ret<ffi::Buffer<DT>>()    \
      .Ctx<ffi::ThreadPool>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(NmpcDenseSolveF64, DenseSolve<ffi::F64>,
                              NMPC_DENSE_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(NmpcDenseSolveF32, DenseSolve<ffi::F32>,
                              NMPC_DENSE_BIND(ffi::F32));
