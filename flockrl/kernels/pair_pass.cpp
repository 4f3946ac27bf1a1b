// The dense pair pass of one env step, fused: what flockrl.sim.flocking.flock_terms gives for
// DensePairs and the ideal channel, computed row by row over each flock's pairs (i, j).
// flockrl/kernels builds this at first use and registers the op's shapes for torch.compile;
// flockrl/sim/pair_kernel.py calls it, and the torch path there is the reference. Only ATen and
// the op registry are included (no pybind11): the op is reached through torch.ops.flockrl.pair_pass.
//
// Conventions as in flocking.py: d_ij = r_i - r_j, s_ij = |d_ij|^2, s_ii = the largest finite
// value (so that i is never its own neighbour), cut-offs strict (s < R^2), the pairs outside a
// cut-off left out (not multiplied by 0), so that s = 0 gives the NaN torch.where gives.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <type_traits>
#include <tuple>
#include <vector>

namespace {

template <typename T>
inline T clamp_like_torch(T x, T limit) {  // NaN stays NaN, as Tensor.clamp
  return x < -limit ? -limit : (x > limit ? limit : x);
}

// The rows [begin, end) of F flocks x N agents, in two passes per row i. First every j, BYTES of T
// at a time (GCC/Clang vector types): s_ij and whether j is within the larger cut-off, the
// indices of those j kept in a list. Then the neighbours alone (a few of the N): each pair's
// terms computed in T as the torch path computes them (the same IEEE operations as torch.where's
// selects), summed in double, so the terms are as near the exact sums as the inputs allow
// whatever order another implementation (the exported controller) sums in. TWO_CUTS: rho != R,
// so the global expert's and the local expert's sums of grad U need masks of their own.
template <typename T, int BYTES, bool TWO_CUTS>
__attribute__((always_inline)) inline void pair_rows(const T* position, const T* velocity, const T* messages,
                                                     int64_t n, int64_t m, T r2, T rho2, T u_max, int64_t begin,
                                                     int64_t end, T* features, T* degree, T* global_action,
                                                     T* local_action, T* received) {
  using Lane = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
  typedef T V __attribute__((vector_size(BYTES)));
  typedef Lane I __attribute__((vector_size(BYTES)));
  constexpr int W = BYTES / sizeof(T);
  const int64_t padded = (n + W - 1) / W * W;
  const bool local_is_radius = rho2 >= r2;  // s < R^2 and s < rho^2: the smaller of the two cuts
  const T far = std::numeric_limits<T>::max(), cut2 = TWO_CUTS ? std::max(r2, rho2) : r2;
  const V zero{}, farv = zero + far;
  I lane{};
  for (int l = 0; l < W; ++l) lane[l] = l;
  // This flock's agents as separate arrays, padded to whole vectors (lanes past N are masked).
  std::vector<T> x(padded), y(padded), vx(padded), vy(padded), sq(padded);
  std::vector<int64_t> near(n), linked(n);
  std::vector<double> sum_received(m);
  int64_t loaded = -1;
  double mean_vx = 0, mean_vy = 0;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t f = row / n, i = row % n;
    if (f != loaded) {
      double sum_vx = 0, sum_vy = 0;
      for (int64_t j = 0; j < n; ++j) {
        const int64_t k = (f * n + j) * 2;
        x[j] = position[k], y[j] = position[k + 1], vx[j] = velocity[k], vy[j] = velocity[k + 1];
        sum_vx += vx[j], sum_vy += vy[j];
      }
      mean_vx = sum_vx / static_cast<double>(n), mean_vy = sum_vy / static_cast<double>(n);
      loaded = f;
    }
    const T xi = x[i], yi = y[i];
    const V xiv = zero + xi, yiv = zero + yi;
    for (int64_t jb = 0; jb < padded; jb += W) {
      V xj, yj;
      std::memcpy(&xj, &x[jb], sizeof(V)), std::memcpy(&yj, &y[jb], sizeof(V));
      const I j = lane + static_cast<Lane>(jb);
      const V dx = xiv - xj, dy = yiv - yj;
      const V s = j == static_cast<Lane>(i) ? farv : dx * dx + dy * dy;
      std::memcpy(&sq[jb], &s, sizeof(V));
    }
    int64_t count = 0;
    for (int64_t j = 0; j < n; ++j) {  // the indices within the cut-off, without a branch per pair
      near[count] = j;
      count += sq[j] < cut2;
    }
    double a4x = 0, a4y = 0, a2x = 0, a2y = 0;  // sum d/s^2, sum d/s within R
    double g4x = 0, g4y = 0, g2x = 0, g2y = 0;  // the same within rho (TWO_CUTS only)
    double deg = 0, nvx = 0, nvy = 0;
    int64_t links = 0;
    for (int64_t c = 0; c < count; ++c) {
      const int64_t j = near[c];
      const T dx = xi - x[j], dy = yi - y[j];
      const T s = sq[j];
      const T inv = T(1) / s;
      if (s < r2) {
        const T w = inv * inv;
        a4x += w * dx, a4y += w * dy, a2x += inv * dx, a2y += inv * dy;
        deg += 1, nvx += vx[j], nvy += vy[j];
        linked[links++] = j;
      }
      if (TWO_CUTS && s < rho2) {
        const T w = inv * inv;
        g4x += w * dx, g4y += w * dy, g2x += inv * dx, g2y += inv * dy;
      }
    }
    const int64_t o = row * 2;
    const double dvx = deg * vx[i] - nvx, dvy = deg * vy[i] - nvy;
    T* feat = features + row * 6;
    const double x6[6] = {dvx, dvy, a4x, a4y, a2x, a2y};
    for (int k = 0; k < 6; ++k) feat[k] = static_cast<T>(x6[k]);
    degree[row] = static_cast<T>(deg);
    // grad U summed over the pairs within rho: 2 sum d/s - 2 sum d/s^2.
    const double grad_rx = 2 * a2x - 2 * a4x, grad_ry = 2 * a2y - 2 * a4y;
    const double grad_gx = TWO_CUTS ? 2 * g2x - 2 * g4x : grad_rx, grad_gy = TWO_CUTS ? 2 * g2y - 2 * g4y : grad_ry;
    const double grad_lx = local_is_radius ? grad_rx : grad_gx, grad_ly = local_is_radius ? grad_ry : grad_gy;
    const double limit = u_max;
    local_action[o] = static_cast<T>(clamp_like_torch(-dvx - grad_lx, limit));
    local_action[o + 1] = static_cast<T>(clamp_like_torch(-dvy - grad_ly, limit));
    const double nf = static_cast<double>(n);  // sum_j (v_i - v_j) = N (v_i - mean v)
    global_action[o] = static_cast<T>(clamp_like_torch(-(nf * (vx[i] - mean_vx)) - grad_gx, limit));
    global_action[o + 1] = static_cast<T>(clamp_like_torch(-(nf * (vy[i] - mean_vy)) - grad_gy, limit));
    if (m > 0) {  // sum_{j in N_i} m_j
      std::fill(sum_received.begin(), sum_received.end(), 0.0);
      const T* sent = messages + f * n * m;
      for (int64_t c = 0; c < links; ++c) {
        const T* mj = sent + linked[c] * m;
        for (int64_t k = 0; k < m; ++k) sum_received[k] += mj[k];
      }
      T* out = received + row * m;
      for (int64_t k = 0; k < m; ++k) out[k] = static_cast<T>(sum_received[k]);
    }
  }
}

// One build runs on any x86-64: AVX2's 32-byte vectors for the first pass where the CPU has them,
// else 16 bytes.
#define FLOCKRL_ROWS_ARGS                                                                                     \
  const T *position, const T *velocity, const T *messages, int64_t n, int64_t m, T r2, T rho2, T u_max,       \
      int64_t begin, int64_t end, T *features, T *degree, T *global_action, T *local_action, T *received
#define FLOCKRL_ROWS_CALL \
  position, velocity, messages, n, m, r2, rho2, u_max, begin, end, features, degree, global_action, local_action, received

template <typename T, bool TWO_CUTS>
void rows_base(FLOCKRL_ROWS_ARGS) {
  pair_rows<T, 16, TWO_CUTS>(FLOCKRL_ROWS_CALL);
}

#if defined(__x86_64__)
template <typename T, bool TWO_CUTS>
__attribute__((target("avx2"))) void rows_avx2(FLOCKRL_ROWS_ARGS) {
  pair_rows<T, 32, TWO_CUTS>(FLOCKRL_ROWS_CALL);
}
#endif

template <typename T>
void rows(bool two_cuts, FLOCKRL_ROWS_ARGS) {
#if defined(__x86_64__)
  if (__builtin_cpu_supports("avx2")) {
    return two_cuts ? rows_avx2<T, true>(FLOCKRL_ROWS_CALL) : rows_avx2<T, false>(FLOCKRL_ROWS_CALL);
  }
#endif
  return two_cuts ? rows_base<T, true>(FLOCKRL_ROWS_CALL) : rows_base<T, false>(FLOCKRL_ROWS_CALL);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> pair_pass(
    const at::Tensor& position, const at::Tensor& velocity, const std::optional<at::Tensor>& messages, double radius,
    double rho, double u_max) {
  TORCH_CHECK(position.dim() == 3 && position.size(2) == 2, "pair_pass: position must be [F, N, 2]");
  TORCH_CHECK(velocity.sizes() == position.sizes(), "pair_pass: velocity must be shaped like position");
  TORCH_CHECK(position.device().is_cpu() && velocity.device().is_cpu(), "pair_pass: CPU tensors only");
  TORCH_CHECK(velocity.scalar_type() == position.scalar_type(), "pair_pass: one dtype");
  const int64_t flocks = position.size(0), n = position.size(1);
  const at::Tensor p = position.contiguous(), v = velocity.contiguous();
  at::Tensor msg;
  int64_t m = 0;
  if (messages.has_value()) {
    msg = messages->contiguous();
    TORCH_CHECK(msg.dim() == 3 && msg.size(0) == flocks && msg.size(1) == n, "pair_pass: messages must be [F, N, M]");
    TORCH_CHECK(msg.scalar_type() == p.scalar_type(), "pair_pass: one dtype");
    m = msg.size(2);
  }
  const auto opts = p.options();
  at::Tensor features = at::empty({flocks, n, 6}, opts), degree = at::empty({flocks, n}, opts);
  at::Tensor global_action = at::empty({flocks, n, 2}, opts), local_action = at::empty({flocks, n, 2}, opts);
  at::Tensor received = at::empty({flocks, n, m}, opts);
  AT_DISPATCH_FLOATING_TYPES(p.scalar_type(), "pair_pass", [&] {
    // The cut-offs in the tensors' dtype, as torch compares a tensor with a Python float.
    const auto r2 = static_cast<scalar_t>(radius * radius), rho2 = static_cast<scalar_t>(rho * rho);
    const auto limit = static_cast<scalar_t>(u_max);
    const scalar_t* mp = m > 0 ? msg.const_data_ptr<scalar_t>() : nullptr;
    const int64_t grain = std::max<int64_t>(1, 8192 / std::max<int64_t>(n, 1));  // rows of about 8k pairs
    at::parallel_for(0, flocks * n, grain, [&](int64_t begin, int64_t end) {
      rows<scalar_t>(r2 != rho2, p.const_data_ptr<scalar_t>(), v.const_data_ptr<scalar_t>(), mp, n, m, r2, rho2, limit, begin, end,
          features.mutable_data_ptr<scalar_t>(), degree.mutable_data_ptr<scalar_t>(),
          global_action.mutable_data_ptr<scalar_t>(), local_action.mutable_data_ptr<scalar_t>(),
          received.mutable_data_ptr<scalar_t>());
    });
  });
  return {features, degree, global_action, local_action, received};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(flockrl, lib) {
  lib.def(
      "pair_pass(Tensor position, Tensor velocity, Tensor? messages, float radius, float rho, float u_max) -> "
      "(Tensor, Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(flockrl, CPU, lib) { lib.impl("pair_pass", &pair_pass); }
