// tanh in place on a contiguous float32 tensor, vectorized: the fused update's forward
// (flockrl/learn/imitation_loss.py), where torch's tanh costs about three of its exps. A rational
// approximation below |x| = 0.5, one exp and one division above (see below); +-inf gives +-1,
// +-0 keeps its sign and NaN stays NaN. Every element takes the same arithmetic wherever it lies
// (the tail goes through the vector code too), so the result does not depend on the threads.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

namespace {

// |x| below kSmall: Eigen's generic_fast_tanh_float, an odd degree-13 numerator over an even
// degree-6 denominator (its error grows to 3e-7 towards 1, so only the small part is kept); x
// itself below kTiny, where float32's tanh x is x. From kSmall on: 1 - 2 / (exp(2|x|) + 1), |x|
// capped at kCap (where that is 1 in float32), with Cephes' expf (range reduction by ln 2 in two
// parts, a degree-5 polynomial).
constexpr float kSmall = 0.5f, kTiny = 0.0004f, kCap = 10.0f;
constexpr float kAlpha[] = {4.89352455891786e-03f, 6.37261928875436e-04f, 1.48572235717979e-05f,
                            5.12229709037114e-08f, -8.60467152213735e-11f, 2.00018790482477e-13f,
                            -2.76076847742355e-16f};  // x^1 .. x^13
constexpr float kBeta[] = {4.89352518554385e-03f, 2.26843463243900e-03f, 1.18534705686654e-04f,
                           1.19825839466702e-06f};  // x^0 .. x^6
constexpr float kLog2e = 1.44269504088896341f, kLn2High = 0.693359375f, kLn2Low = -2.12194440e-4f;
constexpr float kExp[] = {5.0000001201e-1f, 1.6666665459e-1f, 4.1665795894e-2f,
                          8.3334519073e-3f, 1.3981999507e-3f, 1.9875691500e-4f};  // exp r = 1 + r + r^2 (c0 + c1 r + ... + c5 r^5)

// The reference form, for CPUs without AVX2 and FMA.
inline float tanh_one(float a) {
  const float magnitude = std::fabs(a);
  if (!(magnitude >= kSmall)) {  // NaN too
    const float x2 = a * a;
    float p = kAlpha[6];
    for (int k = 5; k >= 0; --k) p = p * x2 + kAlpha[k];
    float q = kBeta[3];
    for (int k = 2; k >= 0; --k) q = q * x2 + kBeta[k];
    return magnitude < kTiny ? a : a * p / q;
  }
  return std::copysign(1.0f - 2.0f / (std::exp(2.0f * std::fmin(magnitude, kCap)) + 1.0f), a);
}

void tanh_base(float* data, int64_t begin, int64_t end) {
  for (int64_t k = begin; k < end; ++k) data[k] = tanh_one(data[k]);
}

#if defined(__x86_64__)
// exp(x) for x in [0, 2 kCap]: x = n ln 2 + r, exp r by its polynomial, 2^n into the exponent bits.
__attribute__((target("avx2,fma"))) inline __m256 exp8(__m256 x) {
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(kLog2e)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2High), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(kLn2Low), r);
  __m256 e = _mm256_set1_ps(kExp[5]);
  for (int k = 4; k >= 0; --k) e = _mm256_fmadd_ps(e, r, _mm256_set1_ps(kExp[k]));
  e = _mm256_fmadd_ps(e, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
  const __m256i scale = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(e, _mm256_castsi256_ps(scale));
}

__attribute__((target("avx2,fma"))) inline __m256 tanh8(__m256 a) {
  const __m256 sign = _mm256_set1_ps(-0.0f), magnitude = _mm256_andnot_ps(sign, a);
  const __m256 x2 = _mm256_mul_ps(a, a);
  __m256 p = _mm256_set1_ps(kAlpha[6]);
  for (int k = 5; k >= 0; --k) p = _mm256_fmadd_ps(p, x2, _mm256_set1_ps(kAlpha[k]));
  __m256 q = _mm256_set1_ps(kBeta[3]);
  for (int k = 2; k >= 0; --k) q = _mm256_fmadd_ps(q, x2, _mm256_set1_ps(kBeta[k]));
  __m256 small = _mm256_div_ps(_mm256_mul_ps(a, p), q);  // NaN stays NaN
  small = _mm256_blendv_ps(small, a, _mm256_cmp_ps(magnitude, _mm256_set1_ps(kTiny), _CMP_LT_OQ));
  const __m256 capped = _mm256_min_ps(magnitude, _mm256_set1_ps(kCap));
  const __m256 e = exp8(_mm256_add_ps(capped, capped));
  const __m256 one = _mm256_set1_ps(1.0f);
  const __m256 large = _mm256_sub_ps(one, _mm256_div_ps(_mm256_set1_ps(2.0f), _mm256_add_ps(e, one)));
  const __m256 signed_large = _mm256_or_ps(large, _mm256_and_ps(a, sign));
  return _mm256_blendv_ps(small, signed_large, _mm256_cmp_ps(magnitude, _mm256_set1_ps(kSmall), _CMP_GE_OQ));
}

__attribute__((target("avx2,fma"))) void tanh_avx2(float* data, int64_t begin, int64_t end) {
  int64_t k = begin;
  for (; k + 8 <= end; k += 8) _mm256_storeu_ps(data + k, tanh8(_mm256_loadu_ps(data + k)));
  if (k < end) {  // the tail through the same code, padded
    float tail[8] = {};
    std::memcpy(tail, data + k, (end - k) * sizeof(float));
    _mm256_storeu_ps(tail, tanh8(_mm256_loadu_ps(tail)));
    std::memcpy(data + k, tail, (end - k) * sizeof(float));
  }
}
#endif

void tanh_(const at::Tensor& x) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat && x.is_contiguous(),
              "tanh_: a contiguous float32 CPU tensor only");
  float* data = x.mutable_data_ptr<float>();
  auto rows = tanh_base;
#if defined(__x86_64__)
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) rows = tanh_avx2;
#endif
  constexpr int64_t grain = 1 << 14;  // elements: a thread's share is worth its start
  at::parallel_for(0, x.numel(), grain, [&](int64_t begin, int64_t end) { rows(data, begin, end); });
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(flockrl, lib) { lib.def("tanh_(Tensor(a!) x) -> ()"); }

TORCH_LIBRARY_IMPL(flockrl, CPU, lib) { lib.impl("tanh_", &tanh_); }
