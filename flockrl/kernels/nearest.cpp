// Each agent's squared distance to its nearest other agent, [F, N, 2] -> [F, N]: the dense path of
// flockrl/sim/measures.py in one pass, min over j != i of dx * dx + dy * dy with dx = x_i - x_j.
// The same numbers bit for bit as the torch formula there (measures._squared, then amin): each
// product and the sum rounded on its own (the library is compiled with -ffp-contract=off, and
// no FMA is asked for), the minimum exact, a NaN anywhere in a row giving NaN as amin does, and
// a flock of one agent inf.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

namespace {

// The rows [begin, end) of F flocks x N agents, BYTES of T at a time (GCC/Clang vector types).
template <typename T, int BYTES>
__attribute__((always_inline)) inline void nearest_rows(const T* position, int64_t n, int64_t begin, int64_t end,
                                                        T* out) {
  using Lane = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
  typedef T V __attribute__((vector_size(BYTES)));
  typedef Lane I __attribute__((vector_size(BYTES)));
  constexpr int W = BYTES / sizeof(T);
  const int64_t padded = (n + W - 1) / W * W;
  const V inf = V{} + std::numeric_limits<T>::infinity();
  I lane{};
  for (int l = 0; l < W; ++l) lane[l] = l;
  std::vector<T> x(padded), y(padded);
  int64_t loaded = -1;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t f = row / n, i = row % n;
    if (f != loaded) {
      for (int64_t j = 0; j < n; ++j) x[j] = position[(f * n + j) * 2], y[j] = position[(f * n + j) * 2 + 1];
      loaded = f;
    }
    const V xi = V{} + x[i], yi = V{} + y[i];
    V best = inf;
    for (int64_t jb = 0; jb < padded; jb += W) {
      V xj, yj;
      std::memcpy(&xj, &x[jb], sizeof(V)), std::memcpy(&yj, &y[jb], sizeof(V));
      const I j = lane + static_cast<Lane>(jb);
      const V dx = xi - xj, dy = yi - yj;
      const V dx2 = dx * dx, dy2 = dy * dy;
      const V s = (j == static_cast<Lane>(i)) | (j >= static_cast<Lane>(n)) ? inf : dx2 + dy2;
      best = (s < best) | (s != s) ? s : best;  // a NaN, once in, stays
    }
    T nearest = best[0];
    for (int l = 1; l < W; ++l) nearest = best[l] < nearest || best[l] != best[l] ? best[l] : nearest;
    out[row] = nearest;
  }
}

template <typename T>
void rows_base(const T* position, int64_t n, int64_t begin, int64_t end, T* out) {
  nearest_rows<T, 16>(position, n, begin, end, out);
}

#if defined(__x86_64__)
template <typename T>
__attribute__((target("avx2"))) void rows_avx2(const T* position, int64_t n, int64_t begin, int64_t end, T* out) {
  nearest_rows<T, 32>(position, n, begin, end, out);
}
#endif

at::Tensor nearest_squared(const at::Tensor& position) {
  TORCH_CHECK(position.dim() == 3 && position.size(2) == 2, "nearest_squared: position must be [F, N, 2]");
  TORCH_CHECK(position.device().is_cpu(), "nearest_squared: CPU tensors only");
  const at::Tensor p = position.contiguous();
  const int64_t flocks = p.size(0), n = p.size(1);
  at::Tensor out = at::empty({flocks, n}, p.options());
  AT_DISPATCH_FLOATING_TYPES(p.scalar_type(), "nearest_squared", [&] {
    const scalar_t* source = p.const_data_ptr<scalar_t>();
    scalar_t* target = out.mutable_data_ptr<scalar_t>();
    const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(n, 1));  // rows of about 16k pairs
    at::parallel_for(0, flocks * n, grain, [&](int64_t begin, int64_t end) {
#if defined(__x86_64__)
      if (__builtin_cpu_supports("avx2")) return rows_avx2<scalar_t>(source, n, begin, end, target);
#endif
      rows_base<scalar_t>(source, n, begin, end, target);
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(flockrl, lib) { lib.def("nearest_squared(Tensor position) -> Tensor"); }

TORCH_LIBRARY_IMPL(flockrl, CPU, lib) { lib.impl("nearest_squared", &nearest_squared); }
