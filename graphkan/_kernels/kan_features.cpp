// Fused CPU kernels of graphkan's KANLinear: the planar feature block
// [silu(x), B_0(x), ..., B_{n-1}(x)] (plane p of a row holds one feature of every input;
// the SiLU plane is optional) and the gradient of a loss with respect to x given the
// gradient of that block, which can overwrite it with the block in the same pass. Exact
// local Cox-de Boor values (see graphkan/functional); splines of order 2-4 on uniform
// grids and every grid of up to 40 knots take vectorised paths. The operators at the end
// (graphkan::kan_linear_forward, ...) are the only way in; README.md beside this file
// says how to add an order, a basis or an instruction-set variant.
#include <ATen/Parallel.h>
#include <torch/all.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstddef>
#include <limits>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

namespace {

// The options of every operator, in one list. Python passes them as one `int[]` in this
// order (a torch.library schema has no struct type): graphkan/_kernels/__init__.py has
// the one mirror, KernelOptions, and the tests compare its field names with
// option_names(). Adding an option is one line here and one field there.
#define GRAPHKAN_KERNEL_OPTIONS(X)                                                      \
  X(int64_t, order)         /* spline order k, 0..kMaxOrder */                           \
  X(bool, uniform)          /* equally spaced knots: the uniform basis may be used */    \
  X(bool, clamp)            /* out_of_grid="clamp": splines see x clamped to the range */ \
  X(bool, write_block)      /* kan_features_grad_x: write the block over its gradient */ \
  X(int64_t, tile_elements) /* rows per tile: about this many block elements, */         \
  X(int64_t, min_tile_rows) /* but at least this many rows */                            \
  X(bool, need_x)           /* kan_linear_backward: the gradients asked for */           \
  X(bool, need_base)                                                                     \
  X(bool, need_spline)                                                                   \
  X(bool, need_scaler)                                                                   \
  X(bool, need_bias)                                                                     \
  X(int64_t, basis)         /* 0 B-splines, 1 rbf, 2 chebyshev, 3 fourier */             \
  X(int64_t, num_bases)     /* functions per input of a basis other than B-splines */ \
  X(bool, local)            /* B-splines by the local route (cost independent of G) */

struct Options {
#define GRAPHKAN_FIELD(type, name) type name{};
  GRAPHKAN_KERNEL_OPTIONS(GRAPHKAN_FIELD)
#undef GRAPHKAN_FIELD

  static constexpr size_t size() {
#define GRAPHKAN_COUNT(type, name) +1
    return 0 GRAPHKAN_KERNEL_OPTIONS(GRAPHKAN_COUNT);
#undef GRAPHKAN_COUNT
  }

  static Options unpack(c10::IntArrayRef values) {
    TORCH_CHECK(values.size() == size(), "graphkan: ", size(), " kernel options expected (",
                names(), "), got ", values.size());
    Options o;
    size_t i = 0;
#define GRAPHKAN_READ(type, name) o.name = static_cast<type>(values[i++]);
    GRAPHKAN_KERNEL_OPTIONS(GRAPHKAN_READ)
#undef GRAPHKAN_READ
    // The tile rule divides by both (tile_rows): 0 would end the process with SIGFPE.
    TORCH_CHECK(o.tile_elements >= 1 && o.min_tile_rows >= 1,
                "graphkan: options tile_elements and min_tile_rows must be >= 1, got ",
                o.tile_elements, " and ", o.min_tile_rows);
    return o;
  }

  // The inverse of unpack: the list the operators take.
  std::vector<int64_t> pack() const {
    std::vector<int64_t> values;
    values.reserve(size());
#define GRAPHKAN_WRITE(type, name) values.push_back(static_cast<int64_t>(name));
    GRAPHKAN_KERNEL_OPTIONS(GRAPHKAN_WRITE)
#undef GRAPHKAN_WRITE
    return values;
  }

  static std::string names() {
    std::string list;
#define GRAPHKAN_NAME(type, name) list += (list.empty() ? "" : ",") + std::string(#name);
    GRAPHKAN_KERNEL_OPTIONS(GRAPHKAN_NAME)
#undef GRAPHKAN_NAME
    return list;
  }
};

constexpr int kMaxOrder = 7;

// Rows per chunk of a parallel row loop: at least `min_rows`, and enough rows for about
// kGrainValues values (at::internal::GRAIN_SIZE, torch's own grain for elementwise loops),
// so that a small layer's loops stay on the calling thread. A molecule batch's layers
// (128 to 800 rows x 16 inputs x 9 planes) otherwise split every pass, and the packing of
// a 16 x 16 weight, between threads: one fork and join of the OpenMP team each, about
// as long as the work on two threads and far longer when a thread of the team waits
// for a core on a loaded machine.
constexpr int64_t kGrainValues = 32768;

inline int64_t grain_rows(int64_t values_per_row, int64_t min_rows) {
  return std::max<int64_t>(min_rows, kGrainValues / std::max<int64_t>(values_per_row, 1));
}

template <typename T>
struct Span {
  int64_t j;      // knot span: t_j <= x < t_{j+1} (t_{m-1} itself belongs to span m-2)
  bool inside;    // t_0 <= x <= t_{m-1}
};

// Knot i of the local scheme, which reads 2k knots around span j: those beyond the ends
// (i < 0 or i > m - 1) repeat the end knot. They feed only the "virtual" functions
// B_i with i < 0 or i >= n, which are dropped: a real B_i uses t_i..t_{i+k+1} alone. Every
// denominator t_b - t_a of the scheme has b - a >= 1, a <= m - 2 and b >= 1, so it stays
// positive after the clamp: no division by zero, and no extended grid is needed (the
// torch scheme in graphkan/functional/bspline.py reads its knots the same way).
template <typename T>
inline T knot(const T* t, int64_t m, int64_t i) {
  return t[i < 0 ? 0 : (i > m - 1 ? m - 1 : i)];
}

template <typename T>
inline Span<T> find_span(const T* t, int64_t m, T x, bool uniform) {
  Span<T> s{0, false};
  if (!(x >= t[0] && x <= t[m - 1])) return s;  // also false for NaN
  s.inside = true;
  int64_t j;
  if (uniform) {
    j = static_cast<int64_t>(std::floor((x - t[0]) / (t[1] - t[0])));
    j = j < 0 ? 0 : (j > m - 2 ? m - 2 : j);
    // Correct rounding so that inputs on a knot land in the span that starts there.
    while (j > 0 && x < t[j]) --j;
    while (j < m - 2 && x >= t[j + 1]) ++j;
  } else {
    int64_t lo = 0, hi = m - 1;  // largest j with t_j <= x, capped at m - 2
    while (hi - lo > 1) {
      int64_t mid = (lo + hi) / 2;
      if (t[mid] <= x) lo = mid; else hi = mid;
    }
    j = lo > m - 2 ? m - 2 : lo;
  }
  s.j = j;
  return s;
}

// Local de Boor: values[q] = B_{j-k+q,k}(x), derivs[q] = B'_{j-k+q,k}(x), q = 0..k.
// The derivative B'_i = k (B_{i,k-1} / (t_{i+k} - t_i) - B_{i+1,k-1} / (t_{i+k+1} - t_{i+1}))
// reuses the last level's quotients: its r-th quotient is B_{j-k+1+r,k-1} / (t_{j+r+1} -
// t_{j+r+1-k}), the second term of derivs[r] and the first of derivs[r + 1]. Dividing
// again cost k (k + 1) more divisions per input, half of the evaluation's on a
// non-uniform cubic grid (the local route evaluates every row and input this way).
//
// With `inv` (the local route on non-uniform grids: SpanIndex) the divisions are products
// with its reciprocals, inv[(L - 1) * stride + a + k] = 1 / (t_{a+L} - t_a), knots clamped
// as in `knot`: one division per de Boor step had become most of an evaluation's time once
// the span search was a table lookup. A template parameter, not a test: with a run-time
// test in the loop that route's step was 5 % slower (64 -> 64 after update_grid, G = 20).
template <typename T, bool kTable = false>
inline void local_basis(const T* t, int64_t m, int64_t j, int k, T x, T* values, T* derivs,
                        const T* inv = nullptr, int64_t stride = 0) {
  T left[kMaxOrder + 1], right[kMaxOrder + 1], quotient[kMaxOrder + 1];
  values[0] = T(1);
  for (int level = 1; level <= k; ++level) {
    left[level] = x - knot(t, m, j + 1 - level);
    right[level] = knot(t, m, j + level) - x;
    const T* reciprocal = kTable ? inv + (level - 1) * stride + k + (j + 1 - level) : inv;
    T saved = T(0);
    for (int r = 0; r < level; ++r) {
      T temp;
      if constexpr (kTable)
        temp = values[r] * reciprocal[r];
      else
        temp = values[r] / (right[r + 1] + left[level - r]);
      quotient[r] = temp;  // the last level's are kept
      values[r] = saved + right[r + 1] * temp;
      saved = left[level - r] * temp;
    }
    values[level] = saved;
  }
  if (derivs == nullptr) return;
  if (k == 0) { derivs[0] = T(0); return; }
  for (int q = 0; q <= k; ++q)
    derivs[q] = static_cast<T>(k) * ((q >= 1 ? quotient[q - 1] : T(0)) - (q <= k - 1 ? quotient[q] : T(0)));
}

// The same on equally spaced knots, from the position u in [0, 1] inside span j: every
// de Boor denominator is level * h, so no division is left; cubic splines use the four
// cardinal polynomials directly. Derivatives are with respect to x (hence inv_h).
template <typename T>
inline void uniform_basis(T u, int k, T inv_h, T* values, T* derivs) {
  if (k == 3) {
    const T v = T(1) - u, u2 = u * u, v2 = v * v;
    values[0] = v2 * v * T(1.0 / 6.0);
    values[3] = u2 * u * T(1.0 / 6.0);
    values[1] = u2 * (T(0.5) * u - T(1)) + T(2.0 / 3.0);
    values[2] = T(1) - values[0] - values[1] - values[3];
    if (derivs != nullptr) {
      derivs[0] = -T(0.5) * v2 * inv_h;
      derivs[3] = T(0.5) * u2 * inv_h;
      derivs[1] = u * (T(1.5) * u - T(2)) * inv_h;
      derivs[2] = -(derivs[0] + derivs[1] + derivs[3]);
    }
    return;
  }
  T lower[kMaxOrder + 1];
  values[0] = T(1);
  for (int level = 1; level <= k; ++level) {
    if (level == k)
      for (int q = 0; q < k; ++q) lower[q] = values[q];
    const T inv_level = T(1) / T(level);
    T saved = T(0);
    for (int r = 0; r < level; ++r) {
      const T temp = values[r] * inv_level;
      values[r] = saved + (T(r + 1) - u) * temp;   // right: (t_{j+r+1} - x) / h
      saved = (u + T(level - r - 1)) * temp;        // left: (x - t_{j+r+1-level}) / h
    }
    values[level] = saved;
  }
  if (derivs != nullptr)
    for (int q = 0; q <= k; ++q)
      derivs[q] = ((q >= 1 ? lower[q - 1] : T(0)) - (q <= k - 1 ? lower[q] : T(0))) * inv_h;
}

// Span and local values of one input; false when x is outside [t_0, t_{m-1}].
template <typename T>
inline bool evaluate(const T* t, int64_t m, int k, bool uniform, T x, int64_t* span, T* values,
                     T* derivs) {
  Span<T> s = find_span(t, m, x, uniform);
  if (!s.inside) return false;
  *span = s.j;
  if (uniform && k >= 1) {
    const T inv_h = T(1) / (t[1] - t[0]);
    T u = (x - t[s.j]) * inv_h;
    u = u < T(0) ? T(0) : (u > T(1) ? T(1) : u);
    uniform_basis(u, k, inv_h, values, derivs);
  } else {
    local_basis(t, m, s.j, k, x, values, derivs);
  }
  return true;
}

// Fast path for cubic splines on uniform grids. With pos = (x - t_0) / h the position on
// the grid, B_i(x) = N(pos - i - 2) for the centred cardinal cubic
//   N(d) = 2/3 - d^2 + |d|^3 / 2 (|d| < 1),  (2 - |d|)^3 / 6 (1 <= |d| < 2),  0 otherwise,
// the polynomials de Boor's triangle gives on equal spacing. The block is planar, so each
// basis of eight neighbouring inputs is one branch-free expression on a short vector and
// one contiguous store. Clamping pos to [0, m - 1] gives exactly zero values and
// derivatives beyond the grid ends.
constexpr int kMaxLanes = 16;  // the per-feature constants are padded to this

template <typename T, int L>
struct VecOf {
  typedef T type __attribute__((vector_size(L * sizeof(T))));
};

template <typename T, int L>
using Vec = typename VecOf<T, L>::type;

// Unaligned whole-vector loads and stores. (Not memcpy: inside the AVX-512 variant GCC
// expanded a 64-byte memcpy as two 32-byte moves and a reload, a store-forwarding stall
// on every load, which made the knot path five times slower than its AVX2 variant.)
template <typename T, int L>
struct UnalignedOf {
  typedef T type __attribute__((vector_size(L * sizeof(T)), aligned(sizeof(T)), may_alias));
};

template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> load(const T* p) {
  return *reinterpret_cast<const typename UnalignedOf<T, L>::type*>(p);
}

template <typename T, int L>
inline __attribute__((always_inline)) void store(T* p, Vec<T, L> v) {
  *reinterpret_cast<typename UnalignedOf<T, L>::type*>(p) = v;
}

template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> vmax(Vec<T, L> a, Vec<T, L> b) {
  return a > b ? a : b;
}

template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> vmin(Vec<T, L> a, Vec<T, L> b) {
  return a < b ? a : b;
}

// The centred cardinal B-spline of order K (degree K) as truncated powers,
//   N_K(d) = 1/K! sum_j (-1)^j C(K+1, j) max((K+1)/2 - |d| - j, 0)^K,
// over the j with (K+1)/2 - j > 0: every piece and the zero tail in one branch-free
// expression (for K = 3: (max(2 - |d|, 0)^3 - 4 max(1 - |d|, 0)^3) / 6). The B-spline
// B_i of a uniform grid is N_K(pos - i - (K+1)/2), pos = (x - t_0) / h.
constexpr double binomial(int n, int k) { return k == 0 ? 1.0 : binomial(n - 1, k - 1) * n / k; }
constexpr double factorial(int n) { return n <= 1 ? 1.0 : n * factorial(n - 1); }

template <typename T, int L, int N>
inline __attribute__((always_inline)) Vec<T, L> vpow(Vec<T, L> v) {
  if constexpr (N == 1) return v;
  else return v * vpow<T, L, N - 1>(v);
}

template <typename T, int L, int K, int P>
inline __attribute__((always_inline)) Vec<T, L> truncated_powers(Vec<T, L> a) {
  // sum_j (-1)^j C(K+1, j) max(c_j - a, 0)^P / P!, c_j = (K+1)/2 - j
  const Vec<T, L> zero = {};
  Vec<T, L> sum = {};
  constexpr int terms = K / 2 + 1;
  for (int j = 0; j < terms; ++j) {
    const T centre = T(0.5 * (K + 1) - j);
    const T weight = T((j % 2 ? -1.0 : 1.0) * binomial(K + 1, j) / factorial(P));
    sum += weight * vpow<T, L, P>(vmax<T, L>(centre - a, zero));
  }
  return sum;
}

template <typename T, int L, int K>
inline __attribute__((always_inline)) Vec<T, L> cardinal(Vec<T, L> d) {
  return truncated_powers<T, L, K, K>(vmax<T, L>(d, -d));
}

// dN_K/dd = -sign(d) 1/(K-1)! sum_j (-1)^j C(K+1, j) max((K+1)/2 - |d| - j, 0)^(K-1), K >= 2
// (continuous, so the value at a knot needs no convention).
template <typename T, int L, int K>
inline __attribute__((always_inline)) Vec<T, L> cardinal_slope(Vec<T, L> d) {
  const Vec<T, L> magnitude = truncated_powers<T, L, K, K - 1>(vmax<T, L>(d, -d));
  return d < T(0) ? magnitude : -magnitude;
}

// Per-feature constants of a uniform grid of order k, padded to whole vectors.
template <typename T>
struct UniformGrid {
  std::vector<T> t0, inv_h, lo, hi;
  int64_t in, padded;
  T last;  // m - 1, the largest position
  UniformGrid(const T* grid, int64_t in_, int64_t m, int k)
      : in(in_), padded((in_ + kMaxLanes - 1) / kMaxLanes * kMaxLanes), last(T(m - 1)) {
    t0.assign(padded, T(0));
    inv_h.assign(padded, T(1));
    lo.assign(padded, T(0));
    hi.assign(padded, T(0));
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      t0[p] = t[0];
      inv_h[p] = T(1) / (t[1] - t[0]);
      lo[p] = t[k];  // the grid range, where clamping stops
      hi[p] = t[m - k - 1];
    }
  }
};

// Loads and stores of the L inputs of a chunk; a partial chunk (the end of a row, `count`
// inputs) goes lane by lane (a guarded loop, which compilers keep inline instead of
// calling memcpy for a few bytes).
template <typename T, int L, bool kFull>
struct Lanes {
  int count;
  inline __attribute__((always_inline)) Vec<T, L> get(const T* src) const {
    if (kFull) return load<T, L>(src);
    Vec<T, L> v = {};
    for (int l = 0; l < L; ++l)
      if (l < count) v[l] = src[l];
    return v;
  }
  inline __attribute__((always_inline)) void put(T* dst, Vec<T, L> v) const {
    if (kFull) {
      store<T, L>(dst, v);
    } else {
      for (int l = 0; l < L; ++l)
        if (l < count) dst[l] = v[l];
    }
  }
};

// exp and sigmoid of vectors (the SiLU plane below and the other bases further down).
template <typename T> struct IntOf;
template <> struct IntOf<float> { typedef int32_t type; };
template <> struct IntOf<double> { typedef int64_t type; };

template <typename T, int L>
using IVec = typename VecOf<typename IntOf<T>::type, L>::type;

// Round to the nearest integer (ties to even) by adding and removing 1.5 * 2^mantissa;
// `bits` receives that integer in the low bits of the sum's representation.
template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> round_magic(Vec<T, L> v, IVec<T, L>* bits) {
  constexpr T magic = sizeof(T) == 8 ? T(6755399441055744.0) : T(12582912.0f);
  const Vec<T, L> shifted = v + magic;  // (no -ffast-math: not folded away)
  *bits = (IVec<T, L>)shifted - (IVec<T, L>)(Vec<T, L>{} + magic);
  return shifted - magic;
}

// exp(v) for every lane; 0 below the smallest normal result, +inf above the largest.
template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> vexp(Vec<T, L> v) {
  typedef Vec<T, L> V;
  constexpr bool dbl = sizeof(T) == 8;
  const T lowest = dbl ? T(-708.0) : T(-87.0f), highest = dbl ? T(709.0) : T(88.0f);
  const V clamped = vmin<T, L>(vmax<T, L>(v, V{} + lowest), V{} + highest);
  IVec<T, L> n;
  const V k = round_magic<T, L>(clamped * T(1.4426950408889634), &n);
  const T ln2_hi = dbl ? T(6.93147180369123816490e-01) : T(0.693359375f);
  const T ln2_lo = dbl ? T(1.90821492927058770002e-10) : T(-2.12194440e-4f);
  const V r = (clamped - k * ln2_hi) - k * ln2_lo;  // |r| <= ln2 / 2
  V p;
  if constexpr (dbl) {  // Taylor to degree 13: error below 1e-17 relative
    p = V{} + T(1.0 / 6227020800.0);
    const double c[] = {1.0 / 479001600.0, 1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0,
                        1.0 / 40320.0,     1.0 / 5040.0,     1.0 / 720.0,     1.0 / 120.0,
                        1.0 / 24.0,        1.0 / 6.0,        0.5,             1.0,
                        1.0};
    for (double ci : c) p = p * r + T(ci);
  } else {  // degree 7: below 1e-8 relative
    p = V{} + T(1.0 / 5040.0);
    const float c[] = {1.0f / 720.0f, 1.0f / 120.0f, 1.0f / 24.0f, 1.0f / 6.0f, 0.5f, 1.0f, 1.0f};
    for (float ci : c) p = p * r + T(ci);
  }
  constexpr int mantissa = dbl ? 52 : 23;
  constexpr int bias = dbl ? 1023 : 127;
  const IVec<T, L> scale_bits = (n + bias) << mantissa;
  V result = p * (V)scale_bits;
  result = v < lowest ? V{} : result;
  result = v > highest ? V{} + std::numeric_limits<T>::infinity() : result;
  return result;
}

// sigmoid(v) = 1 / (1 + exp(-v)) for every lane: the gate of the SiLU plane x * sigmoid(x),
// computed where x is loaded instead of in a torch pass of its own (torch.sigmoid ran at
// about 1.5 ns per value here, a tenth of a small layer's time). 0 at -inf, 1 at +inf.
template <typename T, int L>
inline __attribute__((always_inline)) Vec<T, L> vsigmoid(Vec<T, L> v) {
  return T(1) / (vexp<T, L>(-v) + T(1));
}

template <typename T>
inline T sigmoid(T v) {
  return T(1) / (std::exp(-v) + T(1));
}

// silu'(x) = s (1 + x (1 - s)) with s = sigmoid(x), for a scalar or a vector V of T.
template <typename T, typename V>
inline __attribute__((always_inline)) V silu_slope(V x, V s) {
  return s * (T(1) + x * (T(1) - s));
}

// The end of every chunk: the clamp's zero derivative outside the grid range, the SiLU
// plane and its derivative, the input gradient. Returns x - x: zero, or NaN where x is
// NaN or infinite (the row loop handles those inputs afterwards).
template <typename T, int L, bool kGrad, bool kFull>
inline __attribute__((always_inline)) Vec<T, L> finish_chunk(
    const Lanes<T, L, kFull>& lanes, Vec<T, L> xv, Vec<T, L> lo, Vec<T, L> hi, Vec<T, L> acc,
    bool silu, T* block, const T* grad, T* grad_x, int64_t p, bool clamp, bool write_block) {
  if (kGrad && clamp) acc = (xv < lo) | (xv > hi) ? Vec<T, L>{} : acc;  // d clamp / dx = 0
  if (silu) {
    const Vec<T, L> s = vsigmoid<T, L>(xv);
    if (kGrad) acc += lanes.get(grad + p) * silu_slope<T>(xv, s);
    if (write_block) lanes.put(block + p, xv * s);
  }
  if (kGrad) lanes.put(grad_x + p, acc);
  return xv - xv;
}

// One row of the block, or of its input gradient, for the inputs [p, p + L) (fewer at
// the end of the row: `count`, through a padded copy). Planes are `in` apart.
template <typename T, int L, int K, bool kGrad, bool kFull>
inline __attribute__((always_inline)) Vec<T, L> uniform_chunk(
    const UniformGrid<T>& g, const T* x, bool silu, T* block, const T* grad, T* grad_x,
    int64_t p, int count, int64_t n, bool clamp, bool write_block) {
  typedef Vec<T, L> V;
  const int64_t in = g.in;
  const Lanes<T, L, kFull> lanes{count};
  auto get = [&](const T* src) __attribute__((always_inline)) { return lanes.get(src); };
  auto put = [&](T* dst, V v) __attribute__((always_inline)) { lanes.put(dst, v); };
  const V xv = get(x + p), lo = load<T, L>(&g.lo[p]), hi = load<T, L>(&g.hi[p]);
  const V inv_h = load<T, L>(&g.inv_h[p]);
  const V xc = clamp ? vmin<T, L>(vmax<T, L>(xv, lo), hi) : xv;
  V pos = (xc - load<T, L>(&g.t0[p])) * inv_h;
  pos = pos > T(0) ? pos : V{};  // also maps NaN to 0
  pos = vmin<T, L>(pos, V{} + g.last);
  const int64_t offset = silu ? 1 : 0;
  V acc = {};
  for (int64_t i = 0; i < n; ++i) {
    const V d = pos - T(i + 0.5 * (K + 1));
    T* plane = block + (offset + i) * in + p;
    if (kGrad) acc += get(grad + (offset + i) * in + p) * cardinal_slope<T, L, K>(d);
    if (write_block) put(plane, cardinal<T, L, K>(d));
  }
  if (kGrad) acc *= inv_h;
  return finish_chunk<T, L, kGrad>(lanes, xv, lo, hi, acc, silu, block, grad, grad_x, p, clamp,
                                   write_block);
}

// General grids (after update_grid, say): every B-spline of 8 (AVX2) neighbouring inputs
// by the full Cox-de Boor recursion on vectors, level by level, from the knots stored
// transposed (knot i of every input is contiguous) and one table of reciprocal knot
// differences per level, computed once per call. Written with the weights
//   w_{l,i} = (x - t_i) / (t_{i+l} - t_i),
// the right-hand factor of level l is (t_{i+l+1} - x) / (t_{i+l+1} - t_{i+1}) = 1 - w_{l,i+1},
// so each update is B_i <- w_i B_i + (1 - w_{i+1}) B_{i+1}: one table load, one product
// and two fused multiply-adds, with the differences x - t_i computed once for all levels;
// order 1 is the hat max(0, min(w_{1,i}, 1 - w_{1,i+1})) without the indicators of order 0.
// Together these made the backward pass 0.87-0.97x the time of the two-table recursion
// (128 to 1024 rows x 240 inputs, G = 5, orders 1-4, AMD EPYC, AVX2). (Taking rows in
// groups, each chunk of inputs through eight rows so that the tables are read from L1,
// gained nothing more: the block's stores, not the table loads, bound the loop.)
// The intervals are half-open [t_i, t_{i+1}) except the last, which is closed, as in the
// local scheme (graphkan/functional/bspline.py).
constexpr int64_t kMaxVectorKnots = 40;  // grids with more knots take the scalar scheme

template <typename T>
struct KnotGrid {
  std::vector<T> knots, inverse, lo, hi;
  int64_t in, padded, m;
  int k;
  KnotGrid(const T* grid, int64_t in_, int64_t m_, int k_)
      : in(in_), padded((in_ + kMaxLanes - 1) / kMaxLanes * kMaxLanes), m(m_), k(k_) {
    // Padding lanes get the knots 0, 1, 2, ...: finite differences, results unused.
    knots.resize(m * padded);
    for (int64_t i = 0; i < m; ++i)
      for (int64_t p = 0; p < padded; ++p) knots[i * padded + p] = p < in ? grid[p * m + i] : T(i);
    // 1 / (t_{i+l} - t_i) for l = 1..k and i + l < m (the grid's knots strictly increase).
    inverse.assign(k * m * padded, T(0));
    for (int level = 1; level <= k; ++level)
      for (int64_t i = 0; i + level < m; ++i)
        for (int64_t p = 0; p < padded; ++p)
          inverse[((level - 1) * m + i) * padded + p] =
              T(1) / (knot(i + level, p) - knot(i, p));
    lo.resize(padded);
    hi.resize(padded);
    for (int64_t p = 0; p < padded; ++p) {
      lo[p] = knot(k, p);  // the grid range, where clamping stops
      hi[p] = knot(m - k - 1, p);
    }
  }
  T knot(int64_t i, int64_t p) const { return knots[i * padded + p]; }
  const T* level_inverse(int level, int64_t i) const {
    return &inverse[((level - 1) * m + i) * padded];
  }
};

template <typename T, int L, bool kGrad, bool kFull>
inline __attribute__((always_inline)) Vec<T, L> knot_chunk(
    const KnotGrid<T>& g, const T* x, bool silu, T* block, const T* grad, T* grad_x,
    int64_t p, int count, int64_t n, bool clamp, bool write_block) {
  typedef Vec<T, L> V;
  const int64_t in = g.in, m = g.m, stride = g.padded;
  const int k = g.k;
  const Lanes<T, L, kFull> lanes{count};
  auto get = [&](const T* src) __attribute__((always_inline)) { return lanes.get(src); };
  auto put = [&](T* dst, V v) __attribute__((always_inline)) { lanes.put(dst, v); };
  auto inverse = [&](int level, int64_t i) __attribute__((always_inline)) {
    return load<T, L>(g.level_inverse(level, i) + p);
  };
  const V xv = get(x + p), lo = load<T, L>(&g.lo[p]), hi = load<T, L>(&g.hi[p]);
  const V xc = clamp ? vmin<T, L>(vmax<T, L>(xv, lo), hi) : xv;
  V b[kMaxVectorKnots], lower[kMaxVectorKnots], to_knot[kMaxVectorKnots];
  // x - t_i, exactly zero only where x == t_i, so its sign places x against every knot.
  for (int64_t i = 0; i < m; ++i) to_knot[i] = xc - load<T, L>(&g.knots[i * stride + p]);
  if (kGrad && k == 1) {  // order 1's derivative reads order 0: the interval indicators
    // (NaN fails every comparison: all zero. Selecting with the comparison masks, `mask ?
    // one : zero`, made GCC's AVX-512 code five times slower than its AVX2 code; the masks
    // are -1/0 integers, converted here.)
    for (int64_t i = 0; i + 2 < m; ++i)
      lower[i] = -__builtin_convertvector((to_knot[i] >= T(0)) & (to_knot[i + 1] < T(0)), V);
    lower[m - 2] =
        -__builtin_convertvector((to_knot[m - 2] >= T(0)) & (to_knot[m - 1] <= T(0)), V);
  }
  // Order 1 directly: the hat B_{i,1} = max(0, min(w_{1,i}, 1 - w_{1,i+1})) (the rising
  // side is the smaller on [t_i, t_{i+1}), the falling one on [t_{i+1}, t_{i+2}), one is
  // negative elsewhere), which spares the indicators and a level of the recursion.
  const V zero = {};
  V w = to_knot[0] * inverse(1, 0);
  for (int64_t i = 0; i + 2 < m; ++i) {
    const V w_next = to_knot[i + 1] * inverse(1, i + 1);
    b[i] = vmax<T, L>(vmin<T, L>(w, T(1) - w_next), zero);
    w = w_next;
  }
  for (int level = 2; level <= k; ++level) {
    if (kGrad && level == k)
      for (int64_t i = 0; i + level < m; ++i) lower[i] = b[i];
    w = to_knot[0] * inverse(level, 0);
    for (int64_t i = 0; i + level + 1 < m; ++i) {
      const V w_next = to_knot[i + 1] * inverse(level, i + 1);
      b[i] = w * b[i] + (b[i + 1] - w_next * b[i + 1]);
      w = w_next;
    }
  }
  const int64_t offset = silu ? 1 : 0;
  V acc = {};
  for (int64_t i = 0; i < n; ++i) {
    if (kGrad) {  // B'_{i,k} = k (B_{i,k-1} / (t_{i+k} - t_i) - B_{i+1,k-1} / (t_{i+k+1} - t_{i+1}))
      const V slope = T(k) * (lower[i] * inverse(k, i) - lower[i + 1] * inverse(k, i + 1));
      acc += get(grad + (offset + i) * in + p) * slope;
    }
    if (write_block) put(block + (offset + i) * in + p, b[i]);
  }
  return finish_chunk<T, L, kGrad>(lanes, xv, lo, hi, acc, silu, block, grad, grad_x, p, clamp,
                                   write_block);
}


// ---------------------------------------------------------------------------------------
// The other bases (graphkan/functional/bases.py has their torch reference and the maths):
// Gaussian RBF on per-feature centres (grid (in, G)), Chebyshev T_0..T_{n-1} of tanh z
// and Fourier cos(kz), sin(kz) (grid (in, 2) = [a, b], z = (2x - a - b) / (b - a)). Their
// transcendental functions are vectorised here (exp by Cody-Waite reduction and a Taylor
// polynomial, sin / cos by reduction modulo pi/2), within a few ulps of the C library's.
enum BasisId { kBSpline = 0, kRbf = 1, kChebyshev = 2, kFourier = 3 };
// Their names by id, exported by constants(): graphkan.functional.bases.BASES is checked
// against it (tests/test_kernels.py).
constexpr const char* kBasisNames[] = {"bspline", "rbf", "chebyshev", "fourier"};
// |x - c| / h beyond this: exp(-u^2) is 0 in every float dtype (exp(-1600)); the torch
// reference (_RBF_CLAMP in graphkan/functional/bases.py) clamps at the same value.
constexpr double kRbfClamp = 40.0;

// Whether any lane of a comparison mask is set: one movemask on x86, a loop elsewhere.
template <typename T, int L>
inline __attribute__((always_inline)) bool any_lane(IVec<T, L> mask) {
#if defined(__x86_64__) && defined(__GNUC__)
  const Vec<T, L> bits = __builtin_bit_cast(Vec<T, L>, mask);
  if constexpr (sizeof(T) == 4 && L == 8) return __builtin_ia32_movmskps256(bits) != 0;
  else if constexpr (sizeof(T) == 8 && L == 4) return __builtin_ia32_movmskpd256(bits) != 0;
  else if constexpr (sizeof(T) == 4 && L == 4) return __builtin_ia32_movmskps(bits) != 0;
  else if constexpr (sizeof(T) == 8 && L == 2) return __builtin_ia32_movmskpd(bits) != 0;
#endif
  typename IntOf<T>::type any = 0;
  for (int l = 0; l < L; ++l) any |= mask[l];
  return any != 0;
}

// sin and cos of every lane: v = q pi/2 + r, |r| <= pi/4, by a three-part pi/2 (accurate
// for |v| up to about 1e5 in float32 and 1e9 in float64), then the quadrant q mod 4.
// Larger |v| never comes here: basis_chunk sends those lanes to fourier_lanes.
template <typename T, int L>
inline __attribute__((always_inline)) void vsincos(Vec<T, L> v, Vec<T, L>* sin_out,
                                                   Vec<T, L>* cos_out) {
  typedef Vec<T, L> V;
  constexpr bool dbl = sizeof(T) == 8;
  IVec<T, L> q;
  const V k = round_magic<T, L>(v * T(0.63661977236758134308), &q);
  const T p1 = dbl ? T(1.57079632673412561417e+00) : T(1.5703125f);
  const T p2 = dbl ? T(6.07710050630396597660e-11) : T(4.837512969970703125e-4f);
  const T p3 = dbl ? T(2.02226624871116645580e-21) : T(7.54978995489188216e-8f);
  const V r = ((v - k * p1) - k * p2) - k * p3;
  const V r2 = r * r;
  V s, c;
  if constexpr (dbl) {  // Taylor to r^17 / r^16
    s = V{} + T(1.0 / 355687428096000.0);
    const double cs[] = {-1.0 / 1307674368000.0, 1.0 / 6227020800.0, -1.0 / 39916800.0,
                         1.0 / 362880.0,        -1.0 / 5040.0,       1.0 / 120.0,
                         -1.0 / 6.0,            1.0};
    for (double ci : cs) s = s * r2 + T(ci);
    c = V{} + T(1.0 / 20922789888000.0);
    const double cc[] = {-1.0 / 87178291200.0, 1.0 / 479001600.0, -1.0 / 3628800.0,
                         1.0 / 40320.0,        -1.0 / 720.0,      1.0 / 24.0,
                         -0.5,                 1.0};
    for (double ci : cc) c = c * r2 + T(ci);
  } else {  // Taylor to r^11 / r^10
    s = V{} + T(-1.0f / 39916800.0f);
    const float cs[] = {1.0f / 362880.0f, -1.0f / 5040.0f, 1.0f / 120.0f, -1.0f / 6.0f, 1.0f};
    for (float ci : cs) s = s * r2 + T(ci);
    c = V{} + T(-1.0f / 3628800.0f);
    const float cc[] = {1.0f / 40320.0f, -1.0f / 720.0f, 1.0f / 24.0f, -0.5f, 1.0f};
    for (float ci : cc) c = c * r2 + T(ci);
  }
  s = s * r;
  // Quadrant q: sin = (s, c, -s, -c)[q & 3], cos = (c, -s, -c, s)[q & 3].
  const IVec<T, L> odd = (q & 1) != 0, sin_neg = (q & 2) != 0, cos_neg = ((q + 1) & 2) != 0;
  const V sin_v = odd ? c : s, cos_v = odd ? s : c;
  *sin_out = sin_neg ? -sin_v : sin_v;
  *cos_out = cos_neg ? -cos_v : cos_v;
}

// The Fourier planes of a chunk that holds a lane with |z| > kFourierDirect (an input far
// outside its range, unclamped), lane by lane through the C library: such lanes get
// cos(k z) and sin(k z) of the rounded product k z, as the torch reference computes them
// (the recurrence of the vector path gives those of the exact k z, which part from the
// rounded ones by |k z| eps: at |x| = 1e30 the outputs were 17 % apart, the gradients 3x),
// the other lanes the recurrence. `block` and `grad` point at the first Fourier plane of
// the chunk (planes `in` apart); the grad of a plane is read before the block is written
// over it. Returns, in `acc`, each lane's sum of k (g_sin cos - g_cos sin). By pointer:
// compiled for the baseline ISA, called from AVX2 code.
template <typename T>
constexpr T kFourierDirect = sizeof(T) == 8 ? T(1e6) : T(1e3);

template <typename T, int L, bool kGrad>
__attribute__((noinline, cold)) void fourier_lanes(const Vec<T, L>* z, int count, T* block,
                                                   const T* grad, int64_t in, int64_t half,
                                                   bool write_block, Vec<T, L>* acc) {
  for (int l = 0; l < count; ++l) {
    const T zl = (*z)[l];
    const bool far = std::abs(zl) > kFourierDirect<T>;
    const T c1 = std::cos(zl), s1 = std::sin(zl);
    T c = c1, s = s1, sum = T(0);
    for (int64_t k = 1; k <= half; ++k) {
      if (far) {
        c = std::cos(T(k) * zl);
        s = std::sin(T(k) * zl);
      }
      const int64_t at_cos = (k - 1) * in + l, at_sin = (half + k - 1) * in + l;
      if (kGrad) sum += T(k) * (grad[at_sin] * c - grad[at_cos] * s);
      if (write_block) {
        block[at_cos] = c;
        block[at_sin] = s;
      }
      if (!far) {
        const T c_next = c * c1 - s * s1;
        s = s * c1 + c * s1;
        c = c_next;
      }
    }
    (*acc)[l] = sum;
  }
}

// Per-feature constants of a non-B-spline basis, padded to whole vectors: the range
// [lo, hi] (clamping), `scale` (1 / h for rbf, 2 / (b - a) otherwise), `mid` ((a + b) / 2)
// and for rbf the centres, transposed (centre i of every input contiguous).
template <typename T>
struct BasisGrid {
  std::vector<T> centres, lo, hi, scale, mid;
  int64_t in, padded, n;
  BasisGrid(const T* grid, int64_t in_, int64_t m, int64_t n_, int basis)
      : in(in_), padded((in_ + kMaxLanes - 1) / kMaxLanes * kMaxLanes), n(n_) {
    lo.assign(padded, T(0));
    hi.assign(padded, T(1));
    scale.assign(padded, T(1));
    mid.assign(padded, T(0));
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      lo[p] = t[0];
      hi[p] = t[m - 1];
      scale[p] = basis == kRbf ? T(m - 1) / (t[m - 1] - t[0]) : T(2) / (t[m - 1] - t[0]);
      mid[p] = (t[0] + t[m - 1]) * T(0.5);
    }
    if (basis == kRbf) {
      centres.assign(m * padded, T(0));
      for (int64_t i = 0; i < m; ++i)
        for (int64_t p = 0; p < in; ++p) centres[i * padded + p] = grid[p * m + i];
    }
  }
};

template <typename T, int L, int B, bool kGrad, bool kFull>
inline __attribute__((always_inline)) Vec<T, L> basis_chunk(
    const BasisGrid<T>& g, const T* x, bool silu, T* block, const T* grad, T* grad_x,
    int64_t p, int count, int64_t n, bool clamp, bool write_block) {
  typedef Vec<T, L> V;
  const int64_t in = g.in;
  const Lanes<T, L, kFull> lanes{count};
  auto get = [&](const T* src) __attribute__((always_inline)) { return lanes.get(src); };
  auto put = [&](T* dst, V v) __attribute__((always_inline)) { lanes.put(dst, v); };
  const V xv = get(x + p), lo = load<T, L>(&g.lo[p]), hi = load<T, L>(&g.hi[p]);
  const V scale = load<T, L>(&g.scale[p]);
  const V xc = clamp ? vmin<T, L>(vmax<T, L>(xv, lo), hi) : xv;
  const int64_t offset = silu ? 1 : 0;
  auto plane = [&](int64_t i) __attribute__((always_inline)) { return (offset + i) * in + p; };
  V acc = {};
  if constexpr (B == kRbf) {
    // R_i = exp(-u^2), u = (x - c_i) / h (clamped to +-kRbfClamp, where R_i is 0 in any
    // dtype); R_i' = -2 u R_i / h.
    const V limit = V{} + T(kRbfClamp);
    for (int64_t i = 0; i < n; ++i) {
      V u = (xc - load<T, L>(&g.centres[i * g.padded + p])) * scale;
      u = vmin<T, L>(vmax<T, L>(u, -limit), limit);
      const V e = vexp<T, L>(-(u * u));
      if (kGrad) acc += get(grad + plane(i)) * (u * e);
      if (write_block) put(block + plane(i), e);
    }
    if (kGrad) acc *= T(-2) * scale;
  } else {
    const V z = (xc - load<T, L>(&g.mid[p])) * scale;
    if constexpr (B == kChebyshev) {
      // t = tanh z = 1 - 2 / (exp(2z) + 1) (z clamped to +-20, where tanh is +-1);
      // T_{i+1} = 2t T_i - T_{i-1}, T_i' = i U_{i-1} with U_{i+1} = 2t U_i - U_{i-1}.
      const V zc = vmin<T, L>(vmax<T, L>(z, V{} - T(20)), V{} + T(20));
      const V t = T(1) - T(2) / (vexp<T, L>(zc + zc) + T(1));
      const V two_t = t + t;
      V t_prev = V{} + T(1), t_cur = t, u_prev = V{}, u_cur = V{} + T(1);  // T_0, T_1; U_-1, U_0
      if (write_block) put(block + plane(0), t_prev);
      for (int64_t i = 1; i < n; ++i) {
        if (kGrad) acc += get(grad + plane(i)) * (T(i) * u_cur);
        if (write_block) put(block + plane(i), t_cur);
        const V t_next = two_t * t_cur - t_prev;
        t_prev = t_cur;
        t_cur = t_next;
        if (kGrad) {
          const V u_next = two_t * u_cur - u_prev;
          u_prev = u_cur;
          u_cur = u_next;
        }
      }
      if (kGrad) acc *= (T(1) - t * t) * scale;
    } else {
      // cos(kz), sin(kz) by the angle-addition recurrence from cos z, sin z; chunks with
      // a lane beyond kFourierDirect by fourier_lanes (one compare and a movemask here).
      const int64_t half = n / 2;
      const IVec<T, L> far = (z > kFourierDirect<T>) | (z < -kFourierDirect<T>);  // NaN: false
      if (__builtin_expect(any_lane<T, L>(far), 0)) {
        fourier_lanes<T, L, kGrad>(&z, count, block + plane(0), kGrad ? grad + plane(0) : nullptr,
                                   in, half, write_block, &acc);
        if (kGrad) acc *= scale;
        return finish_chunk<T, L, kGrad>(lanes, xv, lo, hi, acc, silu, block, grad, grad_x, p,
                                         clamp, write_block);
      }
      V s1, c1;
      vsincos<T, L>(z, &s1, &c1);
      V s = s1, c = c1;
      for (int64_t k = 1; k <= half; ++k) {
        if (kGrad)
          acc += T(k) * (get(grad + plane(half + k - 1)) * c - get(grad + plane(k - 1)) * s);
        if (write_block) {
          put(block + plane(k - 1), c);
          put(block + plane(half + k - 1), s);
        }
        const V c_next = c * c1 - s * s1;
        s = s * c1 + c * s1;
        c = c_next;
      }
      if (kGrad) acc *= scale;
    }
  }
  return finish_chunk<T, L, kGrad>(lanes, xv, lo, hi, acc, silu, block, grad, grad_x, p, clamp,
                                   write_block);
}

// Rows of fewer inputs than a vector has lanes (an input layer of 2 or 3 coordinates):
// input by input, with the four non-zero cubics of each from their span, so that no lane
// work is wasted. Same values as the vector path up to rounding.
template <typename T, bool kGrad>
void cubic_rows_narrow(const UniformGrid<T>& g, const T* x, bool silu, T* block,
                       const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n,
                       bool clamp, bool write_block) {
  const int64_t in = g.in, offset = silu ? 1 : 0, width = n + offset;
  const T nan = std::numeric_limits<T>::quiet_NaN();
  for (int64_t r = begin; r < end; ++r) {
    T* br = block + r * width * in;
    const T* dr = kGrad ? grad + r * width * in : nullptr;
    for (int64_t p = 0; p < in; ++p) {
      const T xv = x[r * in + p];
      const T s = silu ? sigmoid(xv) : T(0);
      T xc = xv;
      if (clamp) xc = xc < g.lo[p] ? g.lo[p] : (xc > g.hi[p] ? g.hi[p] : xc);
      T pos = (xc - g.t0[p]) * g.inv_h[p];
      pos = pos > T(0) ? pos : T(0);  // also maps NaN to 0
      pos = pos < g.last ? pos : g.last;
      int64_t span = static_cast<int64_t>(pos);
      span = span < static_cast<int64_t>(g.last) - 1 ? span : static_cast<int64_t>(g.last) - 1;
      const T u = pos - T(span), v = T(1) - u;
      const int64_t first = span - 3;  // B_first .. B_{first+3} are the non-zero ones
      if (kGrad) {
        const T slopes[4] = {-T(0.5) * v * v, u * (T(1.5) * u - T(2)),
                             v * (T(2) - T(1.5) * v), T(0.5) * u * u};
        T acc = T(0);
        for (int q = 0; q < 4; ++q)
          if (first + q >= 0 && first + q < n) acc += dr[(offset + first + q) * in + p] * slopes[q];
        acc *= g.inv_h[p];
        if (clamp && (xv < g.lo[p] || xv > g.hi[p])) acc = T(0);
        if (silu) acc += dr[p] * silu_slope<T>(xv, s);
        grad_x[r * in + p] = std::isnan(xv) ? nan : acc;
      }
      if (write_block) {
        const T u2 = u * u, v2 = v * v;
        const T values[4] = {v2 * v * T(1.0 / 6.0), u2 * (T(0.5) * u - T(1)) + T(2.0 / 3.0),
                             v2 * (T(0.5) * v - T(1)) + T(2.0 / 3.0), u2 * u * T(1.0 / 6.0)};
        if (silu) br[p] = xv * s;
        for (int64_t i = 0; i < n; ++i) br[(offset + i) * in + p] = std::isnan(xv) ? nan : T(0);
        if (!std::isnan(xv))
          for (int q = 0; q < 4; ++q)
            if (first + q >= 0 && first + q < n) br[(offset + first + q) * in + p] = values[q];
      }
    }
  }
}

// Rows [begin, end): the block (kGrad false) or the input gradient, optionally writing the
// block over the gradient it has just read (the backward pass needs both, in that order).
// The two vector schemes as policies of one row loop: Chunk::run computes L inputs.
template <typename T, int L, int K>
struct UniformChunk {
  typedef UniformGrid<T> Grid;
  static constexpr bool kUse512 = true;
  static constexpr bool kVanishAtInfinity = true;  // B-splines: 0 beyond the grid
  template <bool kGrad, bool kFull>
  static inline __attribute__((always_inline)) Vec<T, L> run(
      const Grid& g, const T* x, bool silu, T* block, const T* grad, T* grad_x, int64_t p,
      int count, int64_t n, bool clamp, bool write_block) {
    return uniform_chunk<T, L, K, kGrad, kFull>(g, x, silu, block, grad, grad_x, p, count, n,
                                                clamp, write_block);
  }
};

template <typename T, int L, int K>
struct KnotChunk {
  typedef KnotGrid<T> Grid;
  // GCC's 512-bit code of this recursion ran 5x slower than its 256-bit code on a Xeon
  // (AVX-512); the 256-bit variant serves both.
  static constexpr bool kUse512 = false;
  static constexpr bool kVanishAtInfinity = true;
  template <bool kGrad, bool kFull>
  static inline __attribute__((always_inline)) Vec<T, L> run(
      const Grid& g, const T* x, bool silu, T* block, const T* grad, T* grad_x, int64_t p,
      int count, int64_t n, bool clamp, bool write_block) {
    return knot_chunk<T, L, kGrad, kFull>(g, x, silu, block, grad, grad_x, p, count, n, clamp,
                                          write_block);
  }
};

template <typename T, int L, int B>
struct BasisChunk {
  typedef BasisGrid<T> Grid;
  // The 512-bit variant of the other bases has never run: the machine they were written
  // and measured on has AVX2 only. Until it is tested and timed on an AVX-512 CPU, those
  // CPUs run the tested 256-bit variant (set kUse512 to true to try it).
  static constexpr bool kUse512 = false;
  // Chebyshev polynomials of tanh(+-inf) = +-1 are +-1, not 0: no fix-up at infinity.
  static constexpr bool kVanishAtInfinity = false;
  template <bool kGrad, bool kFull>
  static inline __attribute__((always_inline)) Vec<T, L> run(
      const Grid& g, const T* x, bool silu, T* block, const T* grad, T* grad_x, int64_t p,
      int count, int64_t n, bool clamp, bool write_block) {
    return basis_chunk<T, L, B, kGrad, kFull>(g, x, silu, block, grad, grad_x, p, count, n,
                                              clamp, write_block);
  }
};

template <typename T, int L, bool kGrad, typename Chunk>
inline __attribute__((always_inline)) void chunk_rows(
    const typename Chunk::Grid& g, const T* x, bool silu, T* block, const T* grad,
    T* grad_x, int64_t begin, int64_t end, int64_t n, bool clamp, bool write_block) {
  const int64_t in = g.in, offset = silu ? 1 : 0, width = n + offset;
  for (int64_t r = begin; r < end; ++r) {
    const T* xr = x + r * in;
    T* br = block + r * width * in;
    const T* dr = kGrad ? grad + r * width * in : nullptr;
    T* out = kGrad ? grad_x + r * in : nullptr;
    int64_t p = 0;
    Vec<T, L> special = {};
    for (; p + L <= in; p += L)
      special += Chunk::template run<kGrad, true>(g, xr, silu, br, dr, out, p, L, n, clamp,
                                                  write_block);
    if (p < in)
      special += Chunk::template run<kGrad, false>(g, xr, silu, br, dr, out, p,
                                                   static_cast<int>(in - p), n, clamp, write_block);
    // NaN inputs: their spline features (and input gradients) are NaN, not zero. Infinite
    // ones, unclamped: every B-spline and its derivative is 0 there (beyond the grid),
    // which the closed form gives but the Cox-de Boor recursion, meeting inf * 0, does
    // not; the input gradient is then the SiLU plane's term alone, which is NaN at +-inf
    // (s (1 + x (1 - s)) meets inf * 0, as torch's silu backward does). The sum of x - x
    // over the row is NaN only if some x is NaN or infinite, which keeps the check off
    // the fast path.
    T any = T(0);
    for (int l = 0; l < L; ++l) any += special[l];
    if (any == T(0)) continue;
    for (int64_t q = 0; q < in; ++q) {
      const bool nan = std::isnan(xr[q]);
      if (!nan && !(Chunk::kVanishAtInfinity && !clamp && std::isinf(xr[q]))) continue;
      const T value = nan ? std::numeric_limits<T>::quiet_NaN() : T(0);
      if (write_block)
        for (int64_t i = 0; i < n; ++i) br[(offset + i) * in + q] = value;
      if (kGrad) out[q] = silu ? std::numeric_limits<T>::quiet_NaN() : value;
    }
  }
}

// The row loops compiled three times: for AVX-512 and for AVX2 + FMA (picked at run time
// when the CPU has them) and for the compiler's baseline ISA, so one build serves every
// machine. Vectors hold 64 bytes with AVX-512, else 32.
template <template <typename, int, int> class Chunk, typename T, int K, bool kGrad>
__attribute__((noinline)) void rows_baseline(
    const typename Chunk<T, 16 / sizeof(T), K>::Grid& g, const T* x, bool silu, T* block,
    const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n, bool clamp,
    bool write_block) {
  chunk_rows<T, 16 / sizeof(T), kGrad, Chunk<T, 16 / sizeof(T), K>>(
      g, x, silu, block, grad, grad_x, begin, end, n, clamp, write_block);
}

// The vector variants by level (set_isa, isa), exported by constants() for
// graphkan._kernels.ISA_NAMES.
constexpr const char* kIsaNames[] = {"baseline", "AVX2 + FMA", "AVX-512"};

#if defined(__x86_64__) && defined(__GNUC__)
#define GRAPHKAN_X86 1
template <template <typename, int, int> class Chunk, typename T, int K, bool kGrad>
__attribute__((target("avx2,fma"), noinline)) void rows_avx2(
    const typename Chunk<T, 32 / sizeof(T), K>::Grid& g, const T* x, bool silu, T* block,
    const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n, bool clamp,
    bool write_block) {
  chunk_rows<T, 32 / sizeof(T), kGrad, Chunk<T, 32 / sizeof(T), K>>(
      g, x, silu, block, grad, grad_x, begin, end, n, clamp, write_block);
}

template <template <typename, int, int> class Chunk, typename T, int K, bool kGrad>
__attribute__((target("avx512f,avx512vl,avx512dq,avx2,fma"), noinline)) void rows_avx512(
    const typename Chunk<T, 64 / sizeof(T), K>::Grid& g, const T* x, bool silu, T* block,
    const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n, bool clamp,
    bool write_block) {
  chunk_rows<T, 64 / sizeof(T), kGrad, Chunk<T, 64 / sizeof(T), K>>(
      g, x, silu, block, grad, grad_x, begin, end, n, clamp, write_block);
}

int supported_isa() {  // 2: AVX-512, 1: AVX2 + FMA, 0: baseline
  static const int level =
      __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
              __builtin_cpu_supports("avx512dq")
          ? 2
          : (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") ? 1 : 0);
  return level;
}
#else
int supported_isa() { return 0; }
#endif

// The variant in use: the best the CPU supports unless lowered (tests run every variant).
std::atomic<int> isa_in_use{-1};

int isa_level() {
  const int level = isa_in_use.load(std::memory_order_relaxed);
  return level >= 0 ? level : supported_isa();
}

// The best vector variant of the CPU (or the one set_isa chose) for a policy.
template <template <typename, int, int> class Chunk, typename T, int K, bool kGrad, typename Grid>
void vector_rows(const Grid& g, const T* x, bool silu, T* block, const T* grad, T* grad_x,
                 int64_t begin, int64_t end, int64_t n, bool clamp, bool write_block) {
#ifdef GRAPHKAN_X86
  const int level = isa_level();
  if (level == 2 && Chunk<T, 64 / sizeof(T), K>::kUse512)
    return rows_avx512<Chunk, T, K, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                           write_block);
  if (level == 2)  // a CPU with AVX-512 also runs the AVX2 variant
    return rows_avx2<Chunk, T, K, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                         write_block);
  if (level == 1)
    return rows_avx2<Chunk, T, K, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                         write_block);
#endif
  rows_baseline<Chunk, T, K, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                    write_block);
}

template <typename T, int K, bool kGrad>
void uniform_dispatch_order(const UniformGrid<T>& g, const T* x, bool silu, T* block,
                            const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n,
                            bool clamp, bool write_block) {
  if (K == 3 && g.in < 8)
    return cubic_rows_narrow<T, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                       write_block);
  vector_rows<UniformChunk, T, K, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                         write_block);
}

// Orders with a vector path on uniform grids: 2 to 4 (order 1's derivative jumps at the
// knots, where the span must come from the stored knots: the general scheme does that).
inline bool has_uniform_path(bool uniform, int k) { return uniform && k >= 2 && k <= 4; }

// Every other grid of order >= 1 with few enough knots takes the knot-vector path.
inline bool has_knot_path(int64_t m, int k) { return k >= 1 && m <= kMaxVectorKnots; }

template <typename T, bool kGrad>
void uniform_dispatch(const UniformGrid<T>& g, int k, const T* x, bool silu, T* block,
                      const T* grad, T* grad_x, int64_t begin, int64_t end, int64_t n, bool clamp,
                      bool write_block) {
  switch (k) {
    case 2:
      return uniform_dispatch_order<T, 2, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n,
                                                 clamp, write_block);
    case 3:
      return uniform_dispatch_order<T, 3, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n,
                                                 clamp, write_block);
    default:
      return uniform_dispatch_order<T, 4, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n,
                                                 clamp, write_block);
  }
}

// The block of rows [begin, end) by the general scheme (any order, any grid).
template <typename T>
void generic_features(const T* x, const T* grid, bool silu, T* out, int64_t begin,
                      int64_t end, int64_t in, int64_t m, int k, bool uniform, bool clamp) {
  const int64_t n = m - k - 1;
  const int64_t offset = silu ? 1 : 0;
  const int64_t width = n + offset;
  T values[kMaxOrder + 1];
  for (int64_t r = begin; r < end; ++r) {
    T* row = out + r * width * in;
    if (silu)
      for (int64_t p = 0; p < in; ++p) row[p] = x[r * in + p] * sigmoid(x[r * in + p]);
    T* planes = row + offset * in;
    std::fill(planes, planes + n * in, T(0));
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      T xv = x[r * in + p];
      if (clamp) xv = std::min(std::max(xv, t[k]), t[m - k - 1]);
      if (std::isnan(xv)) {
        for (int64_t i = 0; i < n; ++i) planes[i * in + p] = std::numeric_limits<T>::quiet_NaN();
        continue;
      }
      int64_t j;
      if (!evaluate(t, m, k, uniform, xv, &j, values, static_cast<T*>(nullptr))) continue;
      for (int q = 0; q <= k; ++q) {
        const int64_t i = j - k + q;
        if (i >= 0 && i < n) planes[i * in + p] = values[q];
      }
    }
  }
}

template <typename T>
void generic_grad_x(const T* x, const T* grid, const T* grad, bool silu, T* out,
                    int64_t begin, int64_t end, int64_t in, int64_t m, int k, bool uniform,
                    bool clamp) {
  const int64_t n = m - k - 1;
  const int64_t offset = silu ? 1 : 0;
  const int64_t width = n + offset;
  T values[kMaxOrder + 1], derivs[kMaxOrder + 1];
  for (int64_t r = begin; r < end; ++r) {
    const T* row = grad + r * width * in;
    const T* planes = row + offset * in;
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      const T xv = x[r * in + p];
      T acc = T(0);
      if (silu) {
        const T s = sigmoid(xv);
        acc = row[p] * silu_slope<T>(xv, s);
      }
      if (std::isnan(xv)) {
        out[r * in + p] = std::numeric_limits<T>::quiet_NaN();
        continue;
      }
      // d clamp / dx = 0 outside the grid range: only the base term is left there.
      const bool clamped = clamp && (xv < t[k] || xv > t[m - k - 1]);
      int64_t j;
      if (!clamped && evaluate(t, m, k, uniform, xv, &j, values, derivs)) {
        for (int q = 0; q <= k; ++q) {
          const int64_t i = j - k + q;
          if (i >= 0 && i < n) acc += planes[i * in + p] * derivs[q];
        }
      }
      out[r * in + p] = acc;
    }
  }
}

// Rows of the block (kGrad false) or of the input gradient for a basis other than
// B-splines: one vector scheme for every grid.
template <typename T, bool kGrad>
void basis_rows(int basis, const T* grid, const T* x, bool silu, T* block, const T* grad,
                T* grad_x, int64_t rows, int64_t in, int64_t m, int64_t n, bool clamp,
                bool write_block) {
  const BasisGrid<T> g(grid, in, m, n, basis);
  at::parallel_for(0, rows, grain_rows((n + silu) * in, 16), [&](int64_t begin, int64_t end) {
    switch (basis) {
      case kRbf:
        return vector_rows<BasisChunk, T, kRbf, kGrad>(g, x, silu, block, grad, grad_x, begin,
                                                        end, n, clamp, write_block);
      case kChebyshev:
        return vector_rows<BasisChunk, T, kChebyshev, kGrad>(g, x, silu, block, grad, grad_x,
                                                              begin, end, n, clamp, write_block);
      default:
        return vector_rows<BasisChunk, T, kFourier, kGrad>(g, x, silu, block, grad, grad_x,
                                                            begin, end, n, clamp, write_block);
    }
  });
}

// The block (kGrad false: `block` written, `grad` and `grad_x` null) or the input
// gradient (kGrad true: read from `grad`, written to `grad_x`; with write_block the block
// then overwrites `grad`, so `block == grad`) of `rows` rows, by the path the spec and
// grid allow: the other bases, the uniform closed form, the knot vectors, the scalar scheme.
template <typename T, bool kGrad>
void rows_impl(const T* x, const T* grid, bool silu, T* block, const T* grad, T* grad_x,
               int64_t rows, int64_t in, int64_t m, const Options& o, bool write_block) {
  const int k = static_cast<int>(o.order);
  const bool clamp = o.clamp;
  if (o.basis != kBSpline)
    return basis_rows<T, kGrad>(static_cast<int>(o.basis), grid, x, silu, block, grad, grad_x,
                                rows, in, m, o.num_bases, clamp, write_block);
  const int64_t n = m - k - 1;
  const int64_t grain = grain_rows((n + silu) * in, 16);
  if (has_uniform_path(o.uniform, k)) {
    const UniformGrid<T> g(grid, in, m, k);
    at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
      uniform_dispatch<T, kGrad>(g, k, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                 write_block);
    });
    return;
  }
  if (has_knot_path(m, k)) {
    const KnotGrid<T> g(grid, in, m, k);
    at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
      vector_rows<KnotChunk, T, 0, kGrad>(g, x, silu, block, grad, grad_x, begin, end, n, clamp,
                                          write_block);
    });
    return;
  }
  at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
    if (kGrad)
      generic_grad_x<T>(x, grid, grad, silu, grad_x, begin, end, in, m, k, o.uniform, clamp);
    if (write_block)
      generic_features<T>(x, grid, silu, block, begin, end, in, m, k, o.uniform, clamp);
  });
}

// The packed weight [w_b | w_s c] in the block's planar layout, (out, width, in), and the
// parameter gradients from its gradient: each one pass over the weights.
template <typename T>
void pack_impl(const T* base, const T* spline, const T* scaler, T* out, int64_t rows,
               int64_t in, int64_t n) {
  const int64_t offset = base != nullptr ? 1 : 0, width = n + offset;
  at::parallel_for(0, rows, grain_rows(width * in, 8), [&](int64_t begin, int64_t end) {
    for (int64_t o = begin; o < end; ++o) {
      T* w = out + o * width * in;
      if (base != nullptr)
        for (int64_t p = 0; p < in; ++p) w[p] = base[o * in + p];
      // Plane by plane: contiguous stores, strided loads from the (in, n) splines of row o
      // (a few kB, in L1). Input by input, the stores went `in` elements apart and ran at
      // about 1.4 ns per value on an AMD EPYC: the two packs of a 1024 x 240 -> 240 step
      // took about 4 % of its products' time (a one-row forward of that layer, mostly this
      // packing, took 0.76 ms; plane by plane 0.42 ms).
      const T* s = spline + o * in * n;
      const T* c = scaler != nullptr ? scaler + o * in : nullptr;
      for (int64_t i = 0; i < n; ++i) {
        T* plane = w + (offset + i) * in;
        if (c != nullptr)
          for (int64_t p = 0; p < in; ++p) plane[p] = s[p * n + i] * c[p];
        else
          for (int64_t p = 0; p < in; ++p) plane[p] = s[p * n + i];
      }
    }
  });
}

template <typename T>
void unpack_impl(const T* grad, const T* spline, const T* scaler, T* grad_base, T* grad_spline,
                 T* grad_scaler, int64_t rows, int64_t in, int64_t n, bool has_base) {
  const int64_t offset = has_base ? 1 : 0, width = n + offset;
  at::parallel_for(0, rows, grain_rows(width * in, 8), [&](int64_t begin, int64_t end) {
    for (int64_t o = begin; o < end; ++o) {
      const T* g = grad + o * width * in;
      if (grad_base != nullptr)
        for (int64_t p = 0; p < in; ++p) grad_base[o * in + p] = g[p];
      // Plane by plane, as in pack_impl: contiguous loads from the packed gradient, the
      // strided accesses on the (in, n) splines of row o, which L1 holds. The scaler's
      // gradient sums over i in the same order as input by input would.
      const T* s = spline + o * in * n;
      const T* c = scaler != nullptr ? scaler + o * in : nullptr;
      T* gs = grad_spline != nullptr ? grad_spline + o * in * n : nullptr;
      T* gc = grad_scaler != nullptr ? grad_scaler + o * in : nullptr;
      if (gc != nullptr) std::fill(gc, gc + in, T(0));
      for (int64_t i = 0; i < n; ++i) {
        const T* plane = g + (offset + i) * in;
        if (gs != nullptr) {
          if (c != nullptr)
            for (int64_t p = 0; p < in; ++p) gs[p * n + i] = plane[p] * c[p];
          else
            for (int64_t p = 0; p < in; ++p) gs[p * n + i] = plane[p];
        }
        if (gc != nullptr)
          for (int64_t p = 0; p < in; ++p) gc[p] += plane[p] * s[p * n + i];
      }
    }
  });
}

void check(const torch::Tensor& x, const torch::Tensor& grid, const Options& o) {
  const int64_t order = o.order;
  TORCH_CHECK(x.dim() == 2 && grid.dim() == 2 && x.size(1) == grid.size(0),
              "kan_features: x (rows, in) and grid (in, m) expected");
  TORCH_CHECK(x.is_contiguous() && grid.is_contiguous(), "kan_features: contiguous inputs expected");
  TORCH_CHECK(x.scalar_type() == grid.scalar_type(), "kan_features: x and grid dtypes differ");
  if (o.basis != kBSpline) {
    TORCH_CHECK(o.basis >= kRbf && o.basis <= kFourier, "kan_features: basis must be 0..",
                int(kFourier), ", got ", o.basis);
    TORCH_CHECK(o.basis != kRbf || (grid.size(1) >= 2 && o.num_bases == grid.size(1)),
                "kan_features: rbf needs num_bases == centres >= 2");
    TORCH_CHECK(o.basis == kRbf || grid.size(1) == 2, "kan_features: a (in, 2) range expected");
    TORCH_CHECK(o.basis != kChebyshev || o.num_bases >= 1, "kan_features: num_bases >= 1");
    TORCH_CHECK(o.basis != kFourier || (o.num_bases >= 2 && o.num_bases % 2 == 0),
                "kan_features: fourier needs an even num_bases >= 2");
    return;
  }
  TORCH_CHECK(order >= 0 && order <= kMaxOrder, "kan_features: order must be in [0, ", kMaxOrder,
              "], got ", order);
  TORCH_CHECK(grid.size(1) >= order + 2, "kan_features: too few knots");
}

// Functions per input: G + k B-splines, or the num_bases of another basis.
int64_t functions(const Options& o, int64_t m) {
  return o.basis == kBSpline ? m - o.order - 1 : o.num_bases;
}

template <typename T>
T* data_or_null(const torch::Tensor& t) {
  return t.defined() ? t.data_ptr<T>() : nullptr;
}

// The block of x (with a leading SiLU plane x * sigmoid(x) when `silu`): written into
// `out` (a contiguous (rows, width * in) buffer) when it is defined, else a new tensor.
torch::Tensor features_into(const torch::Tensor& x, const torch::Tensor& grid, bool silu,
                            const Options& o, torch::Tensor out) {
  check(x, grid, o);
  const int64_t rows = x.size(0), in = x.size(1), m = grid.size(1);
  const int64_t width = functions(o, m) + (silu ? 1 : 0);
  if (!out.defined()) {
    out = torch::empty({rows, width * in}, x.options());
  } else {
    TORCH_CHECK(out.is_contiguous() && out.numel() == rows * width * in &&
                    out.scalar_type() == x.scalar_type(),
                "kan_features: out must be a contiguous (rows, width * in) buffer");
  }
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_features", [&] {
    rows_impl<scalar_t, false>(x.data_ptr<scalar_t>(), grid.data_ptr<scalar_t>(), silu,
                               out.data_ptr<scalar_t>(), nullptr, nullptr, rows, in, m, o, true);
  });
  return out;
}

// d loss / d x from d loss / d block, into `out` (contiguous, like x) when it is defined,
// else a new tensor; with o.write_block, `grad` is overwritten by the block.
torch::Tensor features_grad_x(const torch::Tensor& x, const torch::Tensor& grid,
                              const torch::Tensor& grad, bool silu, const Options& o,
                              torch::Tensor out = torch::Tensor()) {
  check(x, grid, o);
  const int64_t rows = x.size(0), in = x.size(1), m = grid.size(1);
  const int64_t width = functions(o, m) + (silu ? 1 : 0);
  TORCH_CHECK(grad.is_contiguous() && grad.numel() == rows * in * width &&
                  grad.scalar_type() == x.scalar_type(),
              "kan_features_grad_x: grad of shape (rows, width * in) expected");
  if (!out.defined()) out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_features_grad_x", [&] {
    scalar_t* g = grad.data_ptr<scalar_t>();
    rows_impl<scalar_t, true>(x.data_ptr<scalar_t>(), grid.data_ptr<scalar_t>(), silu, g, g,
                              out.data_ptr<scalar_t>(), rows, in, m, o, o.write_block);
  });
  return out;
}

// base, scaler: (out, in) like the splines' first two dimensions, or undefined for none.
void check_weights(const torch::Tensor& base, const torch::Tensor& spline,
                   const torch::Tensor& scaler) {
  TORCH_CHECK(spline.dim() == 3 && spline.is_contiguous(),
              "kan_pack_weight: spline weight (out, in, n), contiguous, expected");
  for (const torch::Tensor* t : {&base, &scaler})
    TORCH_CHECK(!t->defined() || (t->dim() == 2 && t->size(0) == spline.size(0) &&
                                  t->size(1) == spline.size(1) && t->is_contiguous() &&
                                  t->scalar_type() == spline.scalar_type()),
                "kan_pack_weight: base weight and scaler must be (out, in) like the splines");
}

// [w_b | w_s c] into `out`, a contiguous (out, width * in) buffer.
torch::Tensor pack_weight_into(const torch::Tensor& base, const torch::Tensor& spline,
                               const torch::Tensor& scaler, torch::Tensor out) {
  check_weights(base, spline, scaler);
  const int64_t rows = spline.size(0), in = spline.size(1), n = spline.size(2);
  TORCH_CHECK(out.is_contiguous() && out.numel() == rows * (n + (base.defined() ? 1 : 0)) * in &&
                  out.scalar_type() == spline.scalar_type(),
              "kan_pack_weight: out must be a contiguous (out, width * in) buffer");
  AT_DISPATCH_FLOATING_TYPES(spline.scalar_type(), "kan_pack_weight", [&] {
    pack_impl<scalar_t>(data_or_null<scalar_t>(base), spline.data_ptr<scalar_t>(),
                        data_or_null<scalar_t>(scaler), out.data_ptr<scalar_t>(), rows, in, n);
  });
  return out;
}

struct WeightGrads {
  torch::Tensor base, spline, scaler;  // undefined where not asked for or absent
};

// Gradients of (base weight, spline weight, scaler) from that of the packed weight.
WeightGrads unpack_grad(const torch::Tensor& grad, const torch::Tensor& spline,
                        const torch::Tensor& scaler, bool has_base, const Options& o) {
  check_weights(torch::Tensor(), spline, scaler);
  const int64_t rows = spline.size(0), in = spline.size(1), n = spline.size(2);
  TORCH_CHECK(grad.is_contiguous() && grad.scalar_type() == spline.scalar_type() &&
                  grad.numel() == rows * (n + (has_base ? 1 : 0)) * in,
              "kan_unpack_grad: gradient of the packed weight expected");
  WeightGrads grads;
  if (has_base && o.need_base) grads.base = torch::empty({rows, in}, spline.options());
  if (o.need_spline) grads.spline = torch::empty_like(spline);
  if (scaler.defined() && o.need_scaler) grads.scaler = torch::empty({rows, in}, spline.options());
  AT_DISPATCH_FLOATING_TYPES(spline.scalar_type(), "kan_unpack_grad", [&] {
    unpack_impl<scalar_t>(grad.data_ptr<scalar_t>(), spline.data_ptr<scalar_t>(),
                          data_or_null<scalar_t>(scaler), data_or_null<scalar_t>(grads.base),
                          data_or_null<scalar_t>(grads.spline),
                          data_or_null<scalar_t>(grads.scaler), rows, in, n, has_base);
  });
  return grads;
}

// ---------------------------------------------------------------------------------------
// The local route (options.local, B-splines only): a cost that does not grow with the grid.
// At any x only k + 1 of an input's G + k B-splines are non-zero, so the spline part of
// the layer is, per row and input, k + 1 coefficient rows scaled and summed: (k + 1) /
// (G + k) of the dense block's product (4 % at G = 100, k = 3), and no block at all. The
// coefficients are packed input-major, (in, P, out) with P = n + 2k rows per input: k
// zero rows on either side of function i's row k + i, so that the k + 1 rows of span j
// are rows j .. j + k with no test at the grid ends (the dropped "virtual" functions read
// zeros). The SiLU branch, the bias and their gradients stay dense products: they do not
// depend on the grid. Values, spans, NaN and infinities are those of the dense route
// (generic_features, generic_grad_x: the same `evaluate`).

// One input's span and k + 1 values (and derivatives, zero where the clamp is active: its
// derivative is zero outside the grid range): kOutside where the splines vanish (x
// outside the knots, or infinite), kNaN where x is NaN.
constexpr int32_t kOutside = -1, kNaN = -2;

//
// On a non-uniform grid the span comes from the input's bucket index (`bucket`, see
// SpanIndex) instead of a binary search over the knots, and de Boor's divisions become
// products with the table of reciprocals (local_basis): a non-uniform grid cost the
// local route far more than a uniform one (64 -> 64, 1024 rows, order 1, one thread, AMD
// EPYC: G = 20 took 3.79 ms after update_grid, 1.99 ms on a uniform grid). With both, and
// the bucket density of SpanIndex::build, G = 20 takes 2.18 ms at order 1 and 3.08-3.10 ms
// at order 3 (from 4.19-4.41; the G = 5 dense step: 2.8-2.9 ms). The span is the same: the
// largest j <= m - 2 with t_j <= x.
template <typename T>
struct InputSpanIndex {  // one input's part of a SpanIndex (below)
  const int32_t* bucket;  // `buckets` spans, one per bucket's left edge
  double scale;           // buckets per unit of x
  int64_t buckets;
  const T* inverse;  // local_basis's reciprocals, k rows of `stride`
  int64_t stride;
};

template <typename T>
inline __attribute__((always_inline)) int32_t local_eval(const T* t, int64_t m, int k,
                                                         bool uniform, bool clamp, T xv,
                                                         T* values, T* derivs,
                                                         const InputSpanIndex<T>* index) {
  if (std::isnan(xv)) return kNaN;
  bool clamped = false;
  if (clamp) {
    const T c = std::min(std::max(xv, t[k]), t[m - k - 1]);
    clamped = c != xv;
    xv = c;
  }
  int64_t j;
  if (index != nullptr) {
    if (!(xv >= t[0] && xv <= t[m - 1])) return kOutside;
    int64_t b = static_cast<int64_t>((double(xv) - double(t[0])) * index->scale);
    b = b < 0 ? 0 : (b > index->buckets - 1 ? index->buckets - 1 : b);
    j = index->bucket[b];  // a bucket's first span: at most a step or two from x's own
    while (j < m - 2 && xv >= t[j + 1]) ++j;
    while (j > 0 && xv < t[j]) --j;
    local_basis<T, true>(t, m, j, k, xv, values, derivs, index->inverse, index->stride);
  } else if (!evaluate(t, m, k, uniform, xv, &j, values, derivs)) {
    return kOutside;
  }
  if (clamped && derivs != nullptr) std::fill(derivs, derivs + k + 1, T(0));
  return static_cast<int32_t>(j);
}

// The loops below visit the coefficients in blocks of inputs of about kLocalBlockBytes,
// which stay in L2 (1.25 MB per core here) while a tile of rows passes over them; the
// spans and values of a tile's rows and a block's inputs are computed once into a buffer
// (kLocalRows rows) and read by the products.
constexpr int64_t kLocalBlockBytes = int64_t(1) << 19;
constexpr int64_t kLocalRows = 32;
// The weight gradient's tiles are larger, about kLocalGradEntries (row, input) pairs: the
// more rows share a span, the fewer read-modify-writes of its coefficient rows (see
// local_grad_w_body).
constexpr int64_t kLocalGradEntries = 8192;

inline int64_t local_grad_rows(int64_t cols, int64_t outs = 0, int64_t bytes = 4) {
  const int64_t rows = kLocalGradEntries / std::max<int64_t>(cols, 1);
  // and a tile of output gradients of at most kLocalBlockBytes / 2
  const int64_t cap = outs > 0 ? (kLocalBlockBytes / 2) / (outs * bytes) : rows;
  return std::max<int64_t>(kLocalRows, std::min(rows, cap));
}

inline int64_t local_block(int64_t P, int64_t outs, int64_t bytes, int64_t in, int64_t parts) {
  const int64_t fit = std::max<int64_t>(1, kLocalBlockBytes / std::max<int64_t>(P * outs * bytes, 1));
  return std::max<int64_t>(1, std::min(fit, (in + parts - 1) / parts));
}

struct LocalGeometry {
  int64_t in, m, k, P, outs;
  bool uniform, clamp;
  // The span index of a non-uniform grid (SpanIndex), null on a uniform one.
  const int32_t* bucket = nullptr;
  const double* scale = nullptr;
  int64_t buckets = 0;
  const void* inverse = nullptr;  // SpanIndex<T>::inverse, per input k rows of `stride`
  int64_t stride = 0;
};

// Per input of a non-uniform grid, `buckets` equal buckets over [t_0, t_{m-1}] (2 to 16
// per span, see build) and the span at each bucket's left edge: x's bucket gives a span
// within a step or two of x's own. Built once per call in O(in (m + buckets)).
template <typename T>
struct SpanIndex {
  std::vector<int32_t> bucket;
  std::vector<double> scale;
  std::vector<T> inverse;  // local_basis's reciprocals, (in, k, m + 2k)
  int64_t buckets = 0, stride = 0, k = 0;

  void build(const T* grid, int64_t in, int64_t m, int64_t order) {
    k = order, stride = m + 2 * k;
    inverse.assign(in * std::max<int64_t>(k, 1) * stride, T(0));
    for (int64_t p = 0; p < in; ++p)
      for (int64_t level = 1; level <= k; ++level)
        for (int64_t a = -k; a < m + k; ++a) {
          const T d = knot(grid + p * m, m, a + level) - knot(grid + p * m, m, a);
          // zero only at pairs no evaluation reads (both beyond one end)
          inverse[(p * k + level - 1) * stride + a + k] = d > T(0) ? T(1) / d : T(0);
        }
    // About 32K entries in all (128 KiB), between 2 and 16 buckets per span: where
    // update_grid crowds the knots (the data's quantiles) a span is a fraction of the mean
    // width, and each extra step of the walk below is a dependent compare and branch (with
    // 2 per span the walk was a sixth of the backward's samples at 64 inputs, G = 20).
    buckets = std::clamp<int64_t>(32768 / std::max<int64_t>(in, 1), 2 * (m - 1), 16 * (m - 1));
    bucket.resize(in * buckets);
    scale.resize(in);
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      const double low = double(t[0]), width = double(t[m - 1]) - low;
      scale[p] = width > 0 ? double(buckets) / width : 0.0;
      int64_t j = 0;
      for (int64_t b = 0; b < buckets; ++b) {
        const double edge = low + double(b) * width / double(buckets);
        while (j < m - 2 && edge >= double(t[j + 1])) ++j;
        bucket[p * buckets + b] = static_cast<int32_t>(j);
      }
    }
  }

  void attach(LocalGeometry& g) const {
    g.bucket = bucket.data(), g.scale = scale.data(), g.buckets = buckets;
    g.inverse = inverse.data(), g.stride = stride;
  }
};

// Spans (and values, and derivatives) of the rows [r0, r1) and inputs [i0, i1) into the
// tile buffers, laid out (row, input[, q]) with `cols` = i1 - i0 inputs per row.
template <typename T, int K1>
inline __attribute__((always_inline)) void local_tile(const T* x, const T* grid, int64_t r0,
                                                     int64_t r1, int64_t i0, int64_t i1,
                                                     const LocalGeometry& g, int32_t* span,
                                                     T* values, T* derivs) {
  const int64_t cols = i1 - i0;
  for (int64_t r = r0; r < r1; ++r)
    for (int64_t p = i0; p < i1; ++p) {
      const int64_t at = (r - r0) * cols + (p - i0);
      InputSpanIndex<T> index{};
      if (g.bucket != nullptr)
        index = {g.bucket + p * g.buckets, g.scale[p], g.buckets,
                 static_cast<const T*>(g.inverse) + p * g.k * g.stride, g.stride};
      span[at] = local_eval(grid + p * g.m, g.m, K1 - 1, g.uniform, g.clamp, x[r * g.in + p],
                            values + at * K1, derivs != nullptr ? derivs + at * K1 : derivs,
                            g.bucket != nullptr ? &index : nullptr);
    }
}

// y[c] += sum_e sum_q values[e, q] wl[i0 + e, span[e] + q, c] for the V * L outputs at y
// (V vectors of L lanes held in registers over every input of the list; V = 1..3 and the
// scalar tail cover the rest of a row).
//
// The sums run in S = K1 independent accumulators per vector (one per coefficient row q,
// fewer where K1 * V would not fit in the 32 vector registers), added at the end: with
// one accumulator per vector, each input's K1 products formed a chain of K1 dependent
// FMAs (4 cycles each), a latency bound below the machine's FMA rate. With this and the
// V = 3 remainder (which had been three single-accumulator passes over every input for
// the last 48 of 240 outputs), the layer's forward at 1024 x 240 -> 240, order 3, one
// thread, went from 8.1-9.4 to 7.3-8.9 ms at G = 20 and from 9.0-10.8 to 8.5 ms at
// G = 100 (AMD EPYC, AVX-512, medians of 41 calls, 3 alternated runs per tree).
template <typename T, int L, int K1, int V>
inline __attribute__((always_inline)) void local_chunk(const int32_t* span, const T* values,
                                                      const T* wl, T* y, int64_t i0,
                                                      int64_t cols, int64_t P, int64_t outs) {
  constexpr int S = K1 * V <= 24 ? K1 : (2 * V <= 24 ? 2 : 1);
  Vec<T, L> acc[S][V];
  for (int v = 0; v < V; ++v) acc[0][v] = load<T, L>(y + v * L);
  for (int q = 1; q < S; ++q)
    for (int v = 0; v < V; ++v) acc[q][v] = Vec<T, L>{};
  constexpr int64_t kLine = 64 / sizeof(T);  // values per cache line
  for (int64_t e = 0; e < cols; ++e) {
    // The rows of an input two ahead, from L2 into L1: without it, each input's first
    // product waited on its load (a sixth of the loop's samples in perf).
    if (e + 2 < cols && span[e + 2] >= 0) {
      const T* ahead = wl + ((i0 + e + 2) * P + span[e + 2]) * outs;
      for (int q = 0; q < K1; ++q)
        for (int64_t c = 0; c < V * L; c += kLine) __builtin_prefetch(ahead + q * outs + c);
    }
    const int32_t j = span[e];
    if (j < 0) continue;
    // One pointer per coefficient row, stepped by `outs`, and constant displacements:
    // with the 16 offsets q * outs + v * L precomputed, GCC spilled them to the stack and
    // the loop spent more instructions on addresses than on products.
    const T* w = wl + ((i0 + e) * P + j) * outs;
    const T* b = values + e * K1;
    for (int q = 0; q < K1; ++q, w += outs) {
      const T bq = b[q];
      for (int v = 0; v < V; ++v) acc[q % S][v] += bq * load<T, L>(w + v * L);
    }
  }
  for (int q = 1; q < S; ++q)
    for (int v = 0; v < V; ++v) acc[0][v] += acc[q][v];
  for (int v = 0; v < V; ++v) store<T, L>(y + v * L, acc[0][v]);
}

template <typename T, int K1>
inline __attribute__((always_inline)) void local_tail(const int32_t* span, const T* values,
                                                     const T* wl, T* y, int64_t i0, int64_t cols,
                                                     int64_t P, int64_t outs, int64_t count) {
  for (int64_t e = 0; e < cols; ++e) {
    const int32_t j = span[e];
    if (j < 0) continue;
    const T* w = wl + ((i0 + e) * P + j) * outs;
    const T* b = values + e * K1;
    for (int64_t c = 0; c < count; ++c) {
      T sum = T(0);
      for (int q = 0; q < K1; ++q) sum += b[q] * w[q * outs + c];
      y[c] += sum;
    }
  }
}

// The forward's spline part for the rows [begin, end) and the inputs [i0, i1), whose
// packed coefficients `wb` (i1 - i0, P, out) an L2-sized block holds.
template <typename T, int L, int K1>
inline __attribute__((always_inline)) void local_forward_body(
    const T* x, const T* grid, const T* wb, T* y, int64_t begin, int64_t end, int64_t i0,
    int64_t i1, const LocalGeometry& g, int32_t* span, T* values) {
  constexpr int V = 4;
  const int64_t outs = g.outs, cols = i1 - i0;
  for (int64_t r0 = begin; r0 < end; r0 += kLocalRows) {
    const int64_t r1 = std::min(end, r0 + kLocalRows);
    local_tile<T, K1>(x, grid, r0, r1, i0, i1, g, span, values, static_cast<T*>(nullptr));
    for (int64_t r = r0; r < r1; ++r) {
      const int32_t* s = span + (r - r0) * cols;
      const T* v = values + (r - r0) * cols * K1;
      T* yr = y + r * outs;
      int64_t o = 0;
      for (; o + V * L <= outs; o += V * L)
        local_chunk<T, L, K1, V>(s, v, wb + o, yr + o, 0, cols, g.P, outs);
      // The remainder in one pass: 3, 2 or 1 vectors, then the scalar tail.
      const int64_t left = (outs - o) / L;
      if (left == 3) local_chunk<T, L, K1, 3>(s, v, wb + o, yr + o, 0, cols, g.P, outs);
      if (left == 2) local_chunk<T, L, K1, 2>(s, v, wb + o, yr + o, 0, cols, g.P, outs);
      if (left == 1) local_chunk<T, L, K1, 1>(s, v, wb + o, yr + o, 0, cols, g.P, outs);
      o += left * L;
      if (o < outs) local_tail<T, K1>(s, v, wb + o, yr + o, 0, cols, g.P, outs, outs - o);
    }
  }
}

// The sum of a vector's lanes, halving (a lane-by-lane loop cost about 40 cycles per input).
template <typename T, int L>
inline __attribute__((always_inline)) T horizontal_sum(Vec<T, L> v) {
  if constexpr (L == 1) {
    return v[0];
  } else {
    Vec<T, L / 2> low, high;
    __builtin_memcpy(&low, &v, sizeof(low));
    __builtin_memcpy(&high, reinterpret_cast<const char*>(&v) + sizeof(low), sizeof(high));
    return horizontal_sum<T, L / 2>(low + high);
  }
}

// sum_c g[c] sum_q d[q] w[q * outs + c]: the derivative-weighted sum of an input's k + 1
// coefficient rows against a row's output gradient, two vector accumulators.
template <typename T, int L, int K1>
inline __attribute__((always_inline)) Vec<T, L> local_comb(const T* w, const T* dq, int64_t outs) {
  Vec<T, L> comb = dq[0] * load<T, L>(w);
  for (int q = 1; q < K1; ++q) comb += dq[q] * load<T, L>(w + q * outs);
  return comb;
}

template <typename T, int L, int K1>
inline __attribute__((always_inline)) T local_dot(const T* w, const T* d, const T* gr,
                                                 int64_t outs) {
  // Two accumulators, unrolled by hand: indexed by (c / L) & 1 they lived on the stack.
  Vec<T, L> acc0 = {}, acc1 = {};
  T dq[K1];
  for (int q = 0; q < K1; ++q) dq[q] = d[q];
  int64_t c = 0;
  for (; c + 2 * L <= outs; c += 2 * L) {
    acc0 += local_comb<T, L, K1>(w + c, dq, outs) * load<T, L>(gr + c);
    acc1 += local_comb<T, L, K1>(w + c + L, dq, outs) * load<T, L>(gr + c + L);
  }
  if (c + L <= outs) {
    acc0 += local_comb<T, L, K1>(w + c, dq, outs) * load<T, L>(gr + c);
    c += L;
  }
  T dot = horizontal_sum<T, L>(acc0 + acc1);
  for (; c < outs; ++c) {
    T comb = T(0);
    for (int q = 0; q < K1; ++q) comb += dq[q] * w[q * outs + c];
    dot += comb * gr[c];
  }
  return dot;
}

// acc[q] = sum over the rows of one span of values[r, q] g[r] for the V * L outputs at
// c, added to the span's k + 1 coefficient rows at dst: one read-modify-write of the
// gradient per span and tile instead of one per row.
template <typename T, int L, int K1, int V>
inline __attribute__((always_inline)) void local_group(const int32_t* rows, int64_t count,
                                                      const T* values, int64_t stride,
                                                      const T* grad, T* dst, int64_t outs,
                                                      int64_t c) {
  Vec<T, L> acc[K1][V] = {};
  constexpr int64_t kLine = 64 / sizeof(T);
  for (int64_t a = 0; a < count; ++a) {
    const int32_t r = rows[a];
    if (a + 1 < count)  // the group's rows are scattered over the tile
      for (int64_t q = 0; q < V * L; q += kLine) __builtin_prefetch(grad + rows[a + 1] * outs + c + q);
    const T* b = values + r * stride;
    const T* gr = grad + r * outs + c;
    for (int v = 0; v < V; ++v) {
      const Vec<T, L> gv = load<T, L>(gr + v * L);
      for (int q = 0; q < K1; ++q) acc[q][v] += b[q] * gv;
    }
  }
  T* d = dst + c;
  for (int q = 0; q < K1; ++q, d += outs)
    for (int v = 0; v < V; ++v) store<T, L>(d + v * L, load<T, L>(d + v * L) + acc[q][v]);
}

// The backward's spline part for the inputs [i0, i1) and the rows [r0, r1), both
// gradients in one pass over each tile's spans, values and derivatives:
//   grad_x[r, p] = sum_q B'_{j-k+q}(x) <wb[p - i0, j + q], g[r]>   (when grad_x != null)
//   grad_wl[p - i0, j + q] += B_{j-k+q}(x[r, p]) g[r]              (when grad_wl != null)
// with `wb` the block's packed coefficients and `grad_wl` its packed gradient, both
// (i1 - i0, P, out). NaN inputs: grad_x NaN, and nan[p] set (the whole block's gradient
// becomes NaN, as the dense product of NaN features gives). The rows of a tile are
// grouped by span (a counting sort): a span's k + 1 coefficient rows stay in L1 while
// its rows pass, and its gradient rows are read and written once per tile.
template <typename T, int L, int K1>
inline __attribute__((always_inline)) void local_backward_body(
    const T* x, const T* grid, const T* wb, const T* grad, T* grad_x, T* grad_wl,
    uint8_t* nan, int64_t r0, int64_t r1, int64_t i0, int64_t i1, const LocalGeometry& g,
    int32_t* span, T* values, T* derivs) {
  constexpr int V = 2;
  const int64_t outs = g.outs, cols = i1 - i0;
  thread_local std::vector<int32_t> starts, sorted;
  const int64_t tile = local_grad_rows(cols, outs, sizeof(T));
  starts.resize(g.P + 1);
  sorted.resize(tile);
  for (int64_t t0 = r0; t0 < r1; t0 += tile) {
    const int64_t t1 = std::min(r1, t0 + tile), count = t1 - t0;
    local_tile<T, K1>(x, grid, t0, t1, i0, i1, g, span, values,
                      grad_x != nullptr ? derivs : static_cast<T*>(nullptr));
    const T* tile_grad = grad + t0 * outs;
    for (int64_t e = 0; e < cols; ++e) {
      // Counting sort of the tile's rows (tile-relative) by span.
      std::fill(starts.begin(), starts.end(), 0);
      for (int64_t r = 0; r < count; ++r) {
        const int32_t j = span[r * cols + e];
        if (j >= 0) {
          ++starts[j + 1];
        } else {
          if (j == kNaN) nan[i0 + e] = 1;
          if (grad_x != nullptr)
            grad_x[(t0 + r) * g.in + i0 + e] =
                j == kNaN ? std::numeric_limits<T>::quiet_NaN() : T(0);
        }
      }
      for (int64_t j = 0; j < g.P; ++j) starts[j + 1] += starts[j];
      const int64_t placed = starts[g.P];
      for (int64_t r = 0; r < count; ++r) {
        const int32_t j = span[r * cols + e];
        if (j >= 0) sorted[starts[j]++] = static_cast<int32_t>(r);
      }
      // starts[j] is now the end of span j's rows.
      const T* tile_values = values + e * K1;
      int64_t a = 0;
      while (a < placed) {
        const int32_t j = span[sorted[a] * cols + e];
        const int64_t b = starts[j];
        if (grad_x != nullptr) {
          const T* w = wb + (e * g.P + j) * outs;
          for (int64_t i = a; i < b; ++i) {
            const int64_t r = sorted[i];
            if (i + 1 < b)  // the next row's output gradient (rows of a span are scattered)
              for (int64_t c = 0; c < outs; c += 64 / int64_t(sizeof(T)))
                __builtin_prefetch(tile_grad + sorted[i + 1] * outs + c);
            grad_x[(t0 + r) * g.in + i0 + e] =
                local_dot<T, L, K1>(w, derivs + (r * cols + e) * K1, tile_grad + r * outs, outs);
          }
        }
        if (grad_wl != nullptr) {
          T* dst = grad_wl + (e * g.P + j) * outs;
          int64_t c = 0;
          for (; c + V * L <= outs; c += V * L)
            local_group<T, L, K1, V>(sorted.data() + a, b - a, tile_values, cols * K1, tile_grad,
                                     dst, outs, c);
          for (; c + L <= outs; c += L)
            local_group<T, L, K1, 1>(sorted.data() + a, b - a, tile_values, cols * K1, tile_grad,
                                     dst, outs, c);
          for (; c < outs; ++c)
            for (int64_t i = a; i < b; ++i) {
              const T* v = tile_values + sorted[i] * cols * K1;
              const T gc = tile_grad[sorted[i] * outs + c];
              for (int q = 0; q < K1; ++q) dst[q * outs + c] += v[q] * gc;
            }
        }
        a = b;
      }
    }
  }
}

// The vector variants of the three loops (the same levels as vector_rows), each for the
// k + 1 = 1..kMaxOrder + 1 values per input as a constant.
#define GRAPHKAN_LOCAL_VARIANTS(NAME, BODY, PARAMS, ARGS)                              \
  template <typename T, int K1>                                                         \
  __attribute__((noinline)) void NAME##_baseline PARAMS {                               \
    BODY<T, 16 / sizeof(T), K1> ARGS;                                                   \
  }                                                                                     \
  GRAPHKAN_LOCAL_X86(NAME, BODY, PARAMS, ARGS)                                           \
  template <typename T, int K1>                                                         \
  void NAME##_k PARAMS {                                                                \
    GRAPHKAN_LOCAL_DISPATCH(NAME, ARGS)                                                 \
    NAME##_baseline<T, K1> ARGS;                                                        \
  }                                                                                     \
  template <typename T>                                                                 \
  void NAME(int k1, GRAPHKAN_UNPAREN PARAMS) {                                           \
    switch (k1) {                                                                       \
      case 1: return NAME##_k<T, 1> ARGS;                                               \
      case 2: return NAME##_k<T, 2> ARGS;                                               \
      case 3: return NAME##_k<T, 3> ARGS;                                               \
      case 4: return NAME##_k<T, 4> ARGS;                                               \
      case 5: return NAME##_k<T, 5> ARGS;                                               \
      case 6: return NAME##_k<T, 6> ARGS;                                               \
      case 7: return NAME##_k<T, 7> ARGS;                                               \
      default: return NAME##_k<T, 8> ARGS;                                              \
    }                                                                                   \
  }
#define GRAPHKAN_UNPAREN(...) __VA_ARGS__
static_assert(kMaxOrder + 1 == 8, "GRAPHKAN_LOCAL_VARIANTS has a case per order");
#ifdef GRAPHKAN_X86
#define GRAPHKAN_LOCAL_X86(NAME, BODY, PARAMS, ARGS)                                    \
  template <typename T, int K1>                                                         \
  __attribute__((target("avx2,fma"), noinline)) void NAME##_avx2 PARAMS {               \
    BODY<T, 32 / sizeof(T), K1> ARGS;                                                   \
  }                                                                                     \
  template <typename T, int K1>                                                         \
  __attribute__((target("avx512f,avx512vl,avx512dq,avx2,fma"), noinline)) void NAME##_avx512 \
      PARAMS {                                                                          \
    BODY<T, 64 / sizeof(T), K1> ARGS;                                                   \
  }
#define GRAPHKAN_LOCAL_DISPATCH(NAME, ARGS)                                             \
  const int level = isa_level();                                                        \
  if (level == 2) return NAME##_avx512<T, K1> ARGS;                                     \
  if (level == 1) return NAME##_avx2<T, K1> ARGS;
#else
#define GRAPHKAN_LOCAL_X86(NAME, BODY, PARAMS, ARGS)
#define GRAPHKAN_LOCAL_DISPATCH(NAME, ARGS)
#endif

GRAPHKAN_LOCAL_VARIANTS(local_forward_rows, local_forward_body,
                        (const T* x, const T* grid, const T* wb, T* y, int64_t begin,
                         int64_t end, int64_t i0, int64_t i1, const LocalGeometry& g,
                         int32_t* span, T* values),
                        (x, grid, wb, y, begin, end, i0, i1, g, span, values))
GRAPHKAN_LOCAL_VARIANTS(local_backward_rows, local_backward_body,
                        (const T* x, const T* grid, const T* wb, const T* grad, T* grad_x,
                         T* grad_wl, uint8_t* nan, int64_t r0, int64_t r1, int64_t i0,
                         int64_t i1, const LocalGeometry& g, int32_t* span, T* values,
                         T* derivs),
                        (x, grid, wb, grad, grad_x, grad_wl, nan, r0, r1, i0, i1, g, span,
                         values, derivs))
#undef GRAPHKAN_LOCAL_VARIANTS
#undef GRAPHKAN_LOCAL_X86
#undef GRAPHKAN_LOCAL_DISPATCH
#undef GRAPHKAN_UNPAREN

// Per-thread tile buffers of the local loops (kept: they are small, and the loops run
// on every call).
template <typename T>
struct LocalBuffers {
  std::vector<int32_t> span;
  std::vector<T> values, derivs;
  void reserve(int64_t cols, int k1) {
    const int64_t entries = std::max(kLocalRows, local_grad_rows(cols)) * cols;
    span.resize(entries);
    values.resize(entries * k1);
    derivs.resize(entries * k1);
  }
};

template <typename T>
LocalBuffers<T>& local_buffers(int64_t cols, int k1) {
  thread_local LocalBuffers<T> buffers;
  buffers.reserve(cols, k1);
  return buffers;
}

// The packed coefficients of the inputs [i0, i1), (i1 - i0, P, out), from the splines
// (out, in, n) and the scaler (out, in), zero-padded: a transpose of each input's
// (out, n) coefficients, in blocks of kTransposeBlock outputs so that the stores fill
// whole cache lines (output by output, each store went to another line: 15 ms for the
// 240 x 103 x 240 coefficients of G = 100, about 4x less blocked). Each block is packed
// into a per-thread buffer just before the rows pass over it, so the layer keeps no
// packed copy of its coefficients: the memory of a step does not grow with G beyond the
// coefficients and their gradient.
constexpr int64_t kTransposeBlock = 16;

template <typename T>
void pack_local_block(const T* spline, const T* scaler, T* wb, int64_t i0, int64_t i1,
                      int64_t outs, int64_t in, int64_t n, int64_t k) {
  const int64_t P = n + 2 * k, cols = i1 - i0;
  for (int64_t e = 0; e < cols; ++e) {
    T* dst = wb + e * P * outs;
    std::fill(dst, dst + k * outs, T(0));
    std::fill(dst + (n + k) * outs, dst + P * outs, T(0));
  }
  // A block's coefficients of output o are one contiguous run spline[o, i0:i1, :].
  for (int64_t o0 = 0; o0 < outs; o0 += kTransposeBlock) {
    const int64_t o1 = std::min(outs, o0 + kTransposeBlock);
    for (int64_t e = 0; e < cols; ++e) {
      const int64_t p = i0 + e;
      T c[kTransposeBlock];
      for (int64_t o = o0; o < o1; ++o) c[o - o0] = scaler != nullptr ? scaler[o * in + p] : T(1);
      T* dst = wb + (e * P + k) * outs;
      for (int64_t i = 0; i < n; ++i)
        for (int64_t o = o0; o < o1; ++o) dst[i * outs + o] = spline[(o * in + p) * n + i] * c[o - o0];
    }
  }
}

// The splines' and the scaler's gradients of the inputs [i0, i1) from the block's packed
// gradient (the transpose back, blocked the same way); NaN where nan[p].
template <typename T>
void unpack_local_block(const T* gwb, const uint8_t* nan, const T* spline, const T* scaler,
                        T* grad_spline, T* grad_scaler, int64_t i0, int64_t i1, int64_t outs,
                        int64_t in, int64_t n, int64_t k) {
  const int64_t P = n + 2 * k, cols = i1 - i0;
  const T qnan = std::numeric_limits<T>::quiet_NaN();
  for (int64_t o0 = 0; o0 < outs; o0 += kTransposeBlock) {
    const int64_t o1 = std::min(outs, o0 + kTransposeBlock);
    for (int64_t e = 0; e < cols; ++e) {
      const int64_t p = i0 + e;
      const T* src = gwb + (e * P + k) * outs;
      T c[kTransposeBlock], dc[kTransposeBlock] = {};
      for (int64_t o = o0; o < o1; ++o) c[o - o0] = scaler != nullptr ? scaler[o * in + p] : T(1);
      for (int64_t i = 0; i < n; ++i)
        for (int64_t o = o0; o < o1; ++o) {
          const T gv = nan[p] ? qnan : src[i * outs + o];
          const int64_t at = (o * in + p) * n + i;
          if (grad_spline != nullptr) grad_spline[at] = gv * c[o - o0];
          dc[o - o0] += gv * spline[at];
        }
      if (grad_scaler != nullptr)
        for (int64_t o = o0; o < o1; ++o) grad_scaler[o * in + p] = dc[o - o0];
    }
  }
}

// The span index of a non-uniform grid in the grid's dtype, kept alive by the caller while
// the loops read it through `g` (nothing on a uniform grid).
struct LocalSpanIndex {
  SpanIndex<float> f32;
  SpanIndex<double> f64;

  void attach(LocalGeometry& g, const torch::Tensor& grid) {
    if (g.uniform) return;
    if (grid.scalar_type() == at::kFloat) {
      f32.build(grid.data_ptr<float>(), g.in, g.m, g.k);
      f32.attach(g);
    } else if (grid.scalar_type() == at::kDouble) {
      f64.build(grid.data_ptr<double>(), g.in, g.m, g.k);
      f64.attach(g);
    }
  }
};

LocalGeometry local_geometry(const torch::Tensor& x, const torch::Tensor& grid,
                             const torch::Tensor& spline, const Options& o) {
  check(x, grid, o);
  TORCH_CHECK(o.basis == kBSpline, "kan_linear: the local route (options.local) is for "
              "B-splines, got basis ", o.basis);
  LocalGeometry g;
  g.in = x.size(1), g.m = grid.size(1), g.k = o.order, g.outs = spline.size(0);
  const int64_t n = g.m - g.k - 1;
  g.P = n + 2 * g.k, g.uniform = o.uniform, g.clamp = o.clamp;
  TORCH_CHECK(spline.dim() == 3 && spline.size(1) == g.in && spline.size(2) == n &&
                  spline.scalar_type() == x.scalar_type(),
              "kan_linear: spline weight (out, ", g.in, ", ", n, ") expected, got ",
              spline.sizes());
  return g;
}

// A thread's buffer for one block of packed coefficients (or of their gradient).
template <typename T>
T* local_block_buffer(int64_t elements, int slot) {
  thread_local std::vector<T> buffers[2];
  if (int64_t(buffers[slot].size()) < elements) buffers[slot].resize(elements);
  return buffers[slot].data();
}

// y = a @ weight^T (+ bias) into `out` (a new tensor when `out` is undefined): the layer's
// one product over its output width. MKL's sgemm on AMD processors (its kernels for other
// vendors' CPUs) takes 2.3-2.7x as long for it when the width is not a multiple of 16, and
// not with the operands swapped, y^T = weight @ a^T (AMD EPYC, one thread, 838 x 648
// features: 510 against 224 us at 15 outputs, 826 against 602 us at 55; at 16 and 64 the
// swap cost 5-8 %): there it is swapped on one thread, elsewhere not. On two threads the
// swap helped at 15 outputs (258 against 149 us) and hurt at 20 (155 against 169 us), so
// it is left out there. Both orders sum the same products.
// -1: the rule above; 0: never swapped; 1: swapped at every width that is not a multiple
// of 16, whatever the processor and threads (set_swapped_products: the tests run both ways
// anywhere).
std::atomic<int> swapped_mode{-1};

bool swapped_product(int64_t outs) {
  const int mode = swapped_mode.load(std::memory_order_relaxed);
  if (mode >= 0) return mode == 1 && outs % 16 != 0;
#ifdef GRAPHKAN_X86
  static const bool amd = __builtin_cpu_is("amd");
  return amd && outs % 16 != 0 && at::get_num_threads() == 1;
#else
  return false;
#endif
}

int64_t set_swapped_products(int64_t mode) {
  return swapped_mode.exchange(mode < 0 ? -1 : (mode > 0 ? 1 : 0));
}

torch::Tensor output_product(const torch::Tensor& a, const torch::Tensor& weight,
                             const std::optional<torch::Tensor>& bias, torch::Tensor out) {
  if (swapped_product(weight.size(0))) {
    const torch::Tensor yt = bias.has_value() ? torch::addmm(bias->unsqueeze(1), weight, a.t())
                                              : torch::mm(weight, a.t());
    if (!out.defined()) return yt.t().contiguous();
    return out.copy_(yt.t());
  }
  if (!out.defined())
    return bias.has_value() ? torch::addmm(*bias, a, weight.t()) : torch::mm(a, weight.t());
  return bias.has_value() ? torch::addmm_out(out, *bias, a, weight.t())
                          : torch::mm_out(out, a, weight.t());
}

// The SiLU branch's input x * sigmoid(x), the dense route's formula (one temporary: the
// (rows, in) tensors of these dense parts are what the local route's memory grows with
// rows by, 16 MB each at 16384 x 240).
torch::Tensor silu_plane(const torch::Tensor& x) { return torch::sigmoid(x).mul_(x); }

// Rows per chunk of the parallel row loops: enough work that a fork and join (and each
// thread's packing of every block) pays.
int64_t local_grain(const LocalGeometry& g) {
  return std::max<int64_t>(kLocalRows, (int64_t(1) << 22) / std::max<int64_t>(g.in * (g.k + 1) * g.outs, 1));
}

torch::Tensor local_forward(const torch::Tensor& x, const torch::Tensor& grid,
                            const torch::Tensor& base, const torch::Tensor& spline,
                            const torch::Tensor& scaler, const std::optional<torch::Tensor>& bias,
                            const Options& o) {
  LocalGeometry g = local_geometry(x, grid, spline, o);
  check_weights(base, spline, scaler);
  const int64_t rows = x.size(0), n = g.P - 2 * g.k;
  LocalSpanIndex index;
  index.attach(g, grid);
  torch::Tensor y;
  if (base.defined())
    y = output_product(silu_plane(x), base, bias, torch::Tensor());
  else if (bias.has_value())
    y = bias->expand({rows, g.outs}).contiguous();
  else
    y = torch::zeros({rows, g.outs}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_linear_local", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* gp = grid.data_ptr<scalar_t>();
    const scalar_t* sp = spline.data_ptr<scalar_t>();
    const scalar_t* cp = data_or_null<scalar_t>(scaler);
    scalar_t* yp = y.data_ptr<scalar_t>();
    const int64_t block = local_block(g.P, g.outs, sizeof(scalar_t), g.in, 1);
    at::parallel_for(0, rows, local_grain(g), [&](int64_t begin, int64_t end) {
      auto& buf = local_buffers<scalar_t>(block, int(g.k) + 1);
      scalar_t* wb = local_block_buffer<scalar_t>(block * g.P * g.outs, 0);
      for (int64_t i0 = 0; i0 < g.in; i0 += block) {
        const int64_t i1 = std::min(g.in, i0 + block);
        pack_local_block<scalar_t>(sp, cp, wb, i0, i1, g.outs, g.in, n, g.k);
        local_forward_rows<scalar_t>(int(g.k) + 1, xp, gp, wb, yp, begin, end, i0, i1, g,
                                     buf.span.data(), buf.values.data());
      }
      for (int64_t r = begin; r < end; ++r)
        for (int64_t p = 0; p < g.in; ++p)
          if (std::isnan(xp[r * g.in + p])) {
            std::fill(yp + r * g.outs, yp + (r + 1) * g.outs,
                      std::numeric_limits<scalar_t>::quiet_NaN());
            break;
          }
    });
  });
  return y;
}

// kan_linear_backward by the local route: the SiLU branch's and the bias's gradients as
// dense products; the splines' part in one pass split by blocks of inputs, each thread
// packing its blocks' coefficients, accumulating their gradient over every row in a
// buffer and unpacking it.
std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor>
local_backward(const torch::Tensor& grad_out, const torch::Tensor& x, const torch::Tensor& grid,
               const torch::Tensor& base, const torch::Tensor& spline_in,
               const torch::Tensor& scaler, const Options& o) {
  const torch::Tensor spline = spline_in.contiguous();
  LocalGeometry g = local_geometry(x, grid, spline, o);
  check_weights(base, spline, scaler);
  const int64_t rows = x.size(0), n = g.P - 2 * g.k;
  LocalSpanIndex index;
  index.attach(g, grid);
  const auto empty = torch::empty({0}, x.options());
  const torch::Tensor grad_bias = o.need_bias ? grad_out.sum(0) : empty;
  const bool need_scaler = scaler.defined() && o.need_scaler;
  const bool need_local_w = o.need_spline || need_scaler;
  const bool has_base = base.defined();
  torch::Tensor grad_x = empty, grad_base = empty, grad_spline = empty, grad_scaler = empty;
  const torch::Tensor sigmoid =
      has_base && (o.need_base || o.need_x) ? torch::sigmoid(x) : torch::Tensor();
  if (has_base && o.need_base) grad_base = torch::mm(grad_out.t(), sigmoid * x);
  if (o.need_x) grad_x = torch::empty_like(x);
  if (o.need_spline) grad_spline = torch::empty_like(spline);
  if (need_scaler) grad_scaler = torch::empty_like(scaler);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_linear_local_backward", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* gp = grid.data_ptr<scalar_t>();
    const scalar_t* gout = grad_out.data_ptr<scalar_t>();
    const scalar_t* sp = spline.data_ptr<scalar_t>();
    const scalar_t* cp = data_or_null<scalar_t>(scaler);
    if (o.need_x || need_local_w) {
      scalar_t* gx = o.need_x ? grad_x.data_ptr<scalar_t>() : nullptr;
      std::vector<uint8_t> nan(g.in, 0);
      const int64_t threads = std::max<int64_t>(1, at::get_num_threads());
      // Half-size blocks: the coefficients, their gradient and a tile of output gradients
      // share L2 here.
      const int64_t block = local_block(2 * g.P, g.outs, sizeof(scalar_t), g.in, threads);
      const int64_t blocks = (g.in + block - 1) / block;
      const int64_t work = rows * g.in * (g.k + 1) * g.outs;
      at::parallel_for(0, blocks, work >= (int64_t(1) << 22) ? 1 : blocks,
                       [&](int64_t begin, int64_t end) {
        auto& buf = local_buffers<scalar_t>(block, int(g.k) + 1);
        scalar_t* wb = o.need_x ? local_block_buffer<scalar_t>(block * g.P * g.outs, 0) : nullptr;
        scalar_t* gwb = need_local_w ? local_block_buffer<scalar_t>(block * g.P * g.outs, 1) : nullptr;
        for (int64_t b = begin; b < end; ++b) {
          const int64_t i0 = b * block, i1 = std::min(g.in, i0 + block);
          if (wb != nullptr) pack_local_block<scalar_t>(sp, cp, wb, i0, i1, g.outs, g.in, n, g.k);
          if (gwb != nullptr) std::fill(gwb, gwb + (i1 - i0) * g.P * g.outs, scalar_t(0));
          local_backward_rows<scalar_t>(int(g.k) + 1, xp, gp, wb, gout, gx, gwb, nan.data(), 0,
                                        rows, i0, i1, g, buf.span.data(), buf.values.data(),
                                        buf.derivs.data());
          if (gwb != nullptr)
            unpack_local_block<scalar_t>(gwb, nan.data(), sp, cp,
                                         o.need_spline ? grad_spline.data_ptr<scalar_t>() : nullptr,
                                         need_scaler ? grad_scaler.data_ptr<scalar_t>() : nullptr,
                                         i0, i1, g.outs, g.in, n, g.k);
        }
      });
    }
  });
  if (o.need_x && has_base) {
    // The SiLU branch's part of the input gradient: (dL/dy w_b) silu'(x), silu'(x) =
    // s (1 + x (1 - s)) built in place (each temporary is a (rows, in) tensor).
    const torch::Tensor slope = torch::rsub(sigmoid, 1).mul_(x).add_(1).mul_(sigmoid);
    grad_x.addcmul_(torch::mm(grad_out, base), slope);
  }
  return {grad_x, grad_base, grad_spline, grad_scaler, grad_bias};
}

// ---------------------------------------------------------------------------------------
// The whole layer, forward and backward: the same steps as KANFunction in
// graphkan/nn/_kan_function.py (which the torch fallback uses), without Python between
// them, which small layers notice. Tiles of rows go through scratch buffers kept per
// thread: torch has no caching allocator on the CPU, so fresh buffers would be mapped and
// zeroed by the operating system page by page on every call.

constexpr int64_t kMaxKeptElements = int64_t(1) << 24;

struct Workspace {
  torch::Tensor block[2], weight[2];  // float, double
};

thread_local Workspace workspace;

torch::Tensor scratch(torch::Tensor* slots, int64_t rows, int64_t cols,
                      const torch::TensorOptions& options) {
  const int64_t numel = rows * cols;
  if (numel > kMaxKeptElements) return torch::empty({rows, cols}, options);
  torch::Tensor& slot = slots[options.dtype() == torch::kDouble ? 1 : 0];
  if (!slot.defined() || slot.numel() < numel) {
    // A kept buffer must be a normal tensor even when it is first needed under
    // torch.inference_mode(): an inference tensor could not be written by the next call
    // outside inference mode (a training step, say). Writing a normal tensor inside
    // inference mode is allowed, so one buffer serves both.
    c10::InferenceMode normal_tensors(false);
    slot = torch::empty({numel}, options);
  }
  return slot.narrow(0, 0, numel).view({rows, cols});
}

// tile_elements is a budget per thread (threads counted up to kMaxTileThreads; the one
// definition of the rule, the torch path does not tile): the products and the row loops
// split each tile between the threads, and thinner tiles cost two threads a few % at
// 1024 rows (kan_orders, 240 inputs: the median of the 64 two-thread cells went from 1.21x
// to 1.15x the floor, the one-thread cells stayed at 1.15x). Beyond one thread's budget a tile
// takes at most half the block, so the kept buffer stays half of what the floor's own
// block gradient holds (one whole-block tile on two threads made the peak 1.48x the
// floor's at 1024 rows, grid 3). Capped so that on many cores a default tile still fits
// the kept buffer (16 x 1M = kMaxKeptElements).
constexpr int64_t kMaxTileThreads = 16;

int64_t tile_rows(int64_t rows, int64_t block_width, const Options& o) {
  const int64_t width = std::max<int64_t>(block_width, 1);
  const int64_t threads = std::clamp<int64_t>(at::get_num_threads(), 1, kMaxTileThreads);
  const int64_t elements =
      std::min(o.tile_elements * threads, std::max(o.tile_elements, rows * width / 2));
  const int64_t budget = std::max(o.min_tile_rows, elements / width);
  const int64_t tiles = std::max<int64_t>(1, (rows + budget - 1) / budget);
  return std::max<int64_t>(1, (rows + tiles - 1) / tiles);
}

torch::Tensor packed_weight(const torch::Tensor& base, const torch::Tensor& spline,
                            const torch::Tensor& scaler) {
  const int64_t width = spline.size(2) + (base.defined() ? 1 : 0);
  return pack_weight_into(
      base, spline, scaler,
      scratch(workspace.weight, spline.size(0), width * spline.size(1), spline.options()));
}

torch::Tensor defined_or_undefined(const std::optional<torch::Tensor>& t) {
  return t.has_value() ? *t : torch::Tensor();
}

// ---------------------------------------------------------------------------------------
// The operators (registered below as graphkan::<name>; torch.compile sees their fake
// versions in graphkan/_kernels/__init__.py).

// y = block(x) @ [w_b | w_s c]^T + bias; base (the SiLU plane), scaler and bias optional.
torch::Tensor kan_linear_forward(const torch::Tensor& x_in, const torch::Tensor& grid,
                                 const std::optional<torch::Tensor>& base_in,
                                 const torch::Tensor& spline,
                                 const std::optional<torch::Tensor>& scaler,
                                 const std::optional<torch::Tensor>& bias,
                                 c10::IntArrayRef options) {
  const Options o = Options::unpack(options);
  const torch::Tensor x = x_in.contiguous(), base = defined_or_undefined(base_in);
  if (o.local)
    return local_forward(x, grid, base.defined() ? base.contiguous() : base, spline.contiguous(),
                         defined_or_undefined(scaler), bias, o);
  const torch::Tensor weight = packed_weight(base, spline.contiguous(), defined_or_undefined(scaler));
  const bool silu = base.defined();
  const int64_t rows = x.size(0), cols = weight.size(1);
  const int64_t tile = tile_rows(rows, cols, o);
  torch::Tensor buffer = scratch(workspace.block, tile, cols, x.options());
  if (rows <= tile) {
    torch::Tensor block = features_into(x, grid, silu, o, buffer.narrow(0, 0, rows));
    return output_product(block, weight, bias, torch::Tensor());
  }
  torch::Tensor out = torch::empty({rows, weight.size(0)}, x.options());
  for (int64_t start = 0; start < rows; start += tile) {
    const int64_t count = std::min(tile, rows - start);
    torch::Tensor block =
        features_into(x.narrow(0, start, count), grid, silu, o, buffer.narrow(0, 0, count));
    output_product(block, weight, bias, out.narrow(0, start, count));
  }
  return out;
}

// Gradients (x, base weight, spline weight, scaler, bias) for the o.need_* asked for; an
// empty tensor for each one not asked for or absent.
std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor>
kan_linear_backward(const torch::Tensor& grad_out_in, const torch::Tensor& x_in,
                    const torch::Tensor& grid, const std::optional<torch::Tensor>& base_in,
                    const torch::Tensor& spline_in,
                    const std::optional<torch::Tensor>& scaler_in, c10::IntArrayRef options) {
  Options o = Options::unpack(options);
  const torch::Tensor grad_out = grad_out_in.contiguous(), x = x_in.contiguous();
  const torch::Tensor spline = spline_in.contiguous();
  const torch::Tensor base = defined_or_undefined(base_in), scaler = defined_or_undefined(scaler_in);
  if (o.local)
    return local_backward(grad_out, x, grid, base.defined() ? base.contiguous() : base, spline,
                          scaler.defined() ? scaler.contiguous() : scaler, o);
  const auto empty = torch::empty({0}, x.options());
  const torch::Tensor grad_bias = o.need_bias ? grad_out.sum(0) : empty;
  const bool need_weight = o.need_base || o.need_spline || o.need_scaler;
  if (!o.need_x && !need_weight) return {empty, empty, empty, empty, grad_bias};
  torch::Tensor weight = packed_weight(base, spline, scaler);
  const bool silu = base.defined();
  const int64_t rows = x.size(0), cols = weight.size(1);
  const int64_t tile = tile_rows(rows, cols, o);
  torch::Tensor buffer = scratch(workspace.block, tile, cols, x.options());
  torch::Tensor grad_x = o.need_x ? torch::empty_like(x) : empty;
  torch::Tensor grad_weight;
  o.write_block = need_weight;  // the input-gradient pass leaves the block for dW
  for (int64_t start = 0; start < std::max<int64_t>(rows, 1); start += tile) {
    const int64_t count = std::min(tile, rows - start);
    const torch::Tensor x_tile = x.narrow(0, start, count);
    const torch::Tensor grad_tile = grad_out.narrow(0, start, count);
    torch::Tensor block = buffer.narrow(0, 0, count);
    if (o.need_x) {
      // One pass reads dL/dblock for the input gradient and writes the block over it.
      torch::mm_out(block, grad_tile, weight);
      features_grad_x(x_tile, grid, block, silu, o, grad_x.narrow(0, start, count));
    } else {
      features_into(x_tile, grid, silu, o, block);
    }
    if (need_weight) {
      if (!grad_weight.defined())
        grad_weight = torch::mm(grad_tile.t(), block);
      else
        grad_weight.addmm_(grad_tile.t(), block);
    }
  }
  if (!need_weight) return {grad_x, empty, empty, empty, grad_bias};
  const WeightGrads grads = unpack_grad(grad_weight, spline, scaler, base.defined(), o);
  auto or_empty = [&](const torch::Tensor& t) { return t.defined() ? t : empty; };
  return {grad_x, or_empty(grads.base), or_empty(grads.spline), or_empty(grads.scaler),
          grad_bias};
}

// The two passes on their own, for the tests (against the torch reference).
// ---------------------------------------------------------------------------------------
// The autograd of kan_linear_forward, in C++: KANLinear's training call on the CPU records
// this node instead of the Python KANFunction (graphkan/nn/_kan_function.py), whose
// Function.apply and Python backward cost a small layer more than its maths (a 128 x 16 ->
// 16 call: 41 us forward and 60 us backward in the operators, about 200 us more through
// apply, the Python backward and its unpacking). The same saved tensors (the inputs only)
// and the same two routes: the fused backward for a first-order backward, and under
// backward(create_graph=True) the closed-form torch gradients (the operator
// kan_linear_backward_reference, whose Python implementation autograd records), so that
// second order stays exact. Both operators are called through the dispatcher below the
// autograd keys, so fake tensors (torch.compile, torch.export) reach their fake kernels.

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

using ForwardFn = torch::Tensor(const torch::Tensor&, const torch::Tensor&,
                                const std::optional<torch::Tensor>&, const torch::Tensor&,
                                const std::optional<torch::Tensor>&,
                                const std::optional<torch::Tensor>&, c10::IntArrayRef);
using BackwardFn = std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor,
                              torch::Tensor>(const torch::Tensor&, const torch::Tensor&,
                                             const torch::Tensor&,
                                             const std::optional<torch::Tensor>&,
                                             const torch::Tensor&,
                                             const std::optional<torch::Tensor>&,
                                             c10::IntArrayRef);

const c10::TypedOperatorHandle<ForwardFn>& forward_op() {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("graphkan::kan_linear_forward", "")
                             .typed<ForwardFn>();
  return op;
}

const c10::TypedOperatorHandle<BackwardFn>& backward_op(bool differentiable) {
  static const auto fused = c10::Dispatcher::singleton()
                                .findSchemaOrThrow("graphkan::kan_linear_backward", "")
                                .typed<BackwardFn>();
  static const auto reference =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("graphkan::kan_linear_backward_reference", "")
          .typed<BackwardFn>();
  return differentiable ? reference : fused;
}

std::optional<torch::Tensor> optional(const torch::Tensor& t) {
  return t.defined() ? std::optional<torch::Tensor>(t) : std::nullopt;
}

struct KANLinearFunction : public torch::autograd::Function<KANLinearFunction> {
  static torch::Tensor forward(AutogradContext* ctx, const torch::Tensor& x,
                               const torch::Tensor& grid,
                               const std::optional<torch::Tensor>& base,
                               const torch::Tensor& spline,
                               const std::optional<torch::Tensor>& scaler,
                               const std::optional<torch::Tensor>& bias,
                               c10::IntArrayRef options) {
    ctx->save_for_backward(
        {x, grid, defined_or_undefined(base), spline, defined_or_undefined(scaler)});
    ctx->saved_data["options"] = options.vec();
    ctx->saved_data["bias"] = bias.has_value() && bias->defined();
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    return forward_op().call(x, grid, base, spline, scaler, bias, options);
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const torch::Tensor &x = saved[0], &grid = saved[1], &base = saved[2], &spline = saved[3],
                        &scaler = saved[4];
    const bool has_bias = ctx->saved_data["bias"].toBool();
    // needs_input_grad counts the tensor inputs only: an absent optional has no edge.
    size_t edge = 0;
    auto next = [&](bool present) { return present && ctx->needs_input_grad(edge++); };
    Options o = Options::unpack(ctx->saved_data["options"].toIntVector());
    o.need_x = next(true);
    next(true);  // the grid: a buffer, never differentiated
    o.need_base = next(base.defined());
    o.need_spline = next(true);
    o.need_scaler = next(scaler.defined());
    o.need_bias = next(has_bias);
    const std::vector<int64_t> options = o.pack();
    // backward(create_graph=True) runs with grad mode on: gradients that autograd records.
    const bool differentiable = at::GradMode::is_enabled();
    std::tuple<torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor, torch::Tensor> g;
    if (differentiable) {
      g = backward_op(true).call(grads[0], x, grid, optional(base), spline, optional(scaler),
                                 options);
    } else {
      at::AutoDispatchBelowADInplaceOrView below_autograd;
      g = backward_op(false).call(grads[0], x, grid, optional(base), spline, optional(scaler),
                                  options);
    }
    auto wanted = [](bool need, const torch::Tensor& t) { return need ? t : torch::Tensor(); };
    return {wanted(o.need_x, std::get<0>(g)),
            torch::Tensor(),
            wanted(o.need_base, std::get<1>(g)),
            wanted(o.need_spline, std::get<2>(g)),
            wanted(o.need_scaler, std::get<3>(g)),
            wanted(o.need_bias, std::get<4>(g)),
            torch::Tensor()};
  }
};

torch::Tensor kan_linear_forward_autograd(const torch::Tensor& x, const torch::Tensor& grid,
                                          const std::optional<torch::Tensor>& base,
                                          const torch::Tensor& spline,
                                          const std::optional<torch::Tensor>& scaler,
                                          const std::optional<torch::Tensor>& bias,
                                          c10::IntArrayRef options) {
  auto requires_grad = [](const std::optional<torch::Tensor>& t) {
    return t.has_value() && t->defined() && t->requires_grad();
  };
  // Nothing to record (no_grad, inference_mode, KANFunction's own forward, constants):
  // the kernel below autograd, without a node to build and throw away.
  if (!at::GradMode::is_enabled() ||
      !(x.requires_grad() || grid.requires_grad() || spline.requires_grad() ||
        requires_grad(base) || requires_grad(scaler) || requires_grad(bias))) {
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    return forward_op().call(x, grid, base, spline, scaler, bias, options);
  }
  return KANLinearFunction::apply(x, grid, base, spline, scaler, bias, options);
}

torch::Tensor kan_features(const torch::Tensor& x, const torch::Tensor& grid, bool silu,
                           c10::IntArrayRef options) {
  return features_into(x, grid, silu, Options::unpack(options), torch::Tensor());
}

torch::Tensor kan_features_grad_x(const torch::Tensor& x, const torch::Tensor& grid,
                                  const torch::Tensor& grad,
                                  bool silu, c10::IntArrayRef options) {
  return features_grad_x(x, grid, grad, silu, Options::unpack(options));
}

void release_workspace() { workspace = Workspace(); }

int64_t workspace_bytes() {
  int64_t total = 0;
  for (const torch::Tensor* slots : {workspace.block, workspace.weight})
    for (int i = 0; i < 2; ++i)
      if (slots[i].defined()) total += slots[i].numel() * slots[i].element_size();
  return total;
}

// Use at most this vector variant (2: AVX-512, 1: AVX2 + FMA, 0: baseline; -1: the best
// available); returns the variant now in use.
int64_t set_isa(int64_t level) {
  isa_in_use.store(level < 0 ? -1 : static_cast<int>(std::min<int64_t>(level, supported_isa())));
  return isa_level();
}

// The vector variant in use (2 AVX-512, 1 AVX2 + FMA, 0 the compiler's baseline).
int64_t isa_in_use_level() { return isa_level(); }

std::string option_names() { return Options::names(); }

// The constants Python reads instead of typing them again (graphkan._kernels.kernel_constants).
std::string constants() {
  auto joined = [](const auto& names) {
    std::string list;
    for (const char* name : names) list += (list.empty() ? "" : "|") + std::string(name);
    return list;
  };
  return "max_order=" + std::to_string(kMaxOrder) +
         ",max_tile_threads=" + std::to_string(kMaxTileThreads) +
         ",max_vector_knots=" + std::to_string(kMaxVectorKnots) +
         ",rbf_clamp=" + std::to_string(static_cast<int>(kRbfClamp)) +
         ",bases=" + joined(kBasisNames) + ",isa=" + joined(kIsaNames);
}

// How many threads at::parallel_for gives a loop over `rows` rows in chunks of at least
// `grain` (the row loops' own grain is 16). 1 whatever torch.set_num_threads says means
// the library was compiled without OpenMP, whose pragma at::parallel_for is made of.
int64_t parallel_threads(int64_t rows, int64_t grain) {
  std::atomic<uint64_t> seen{0};
  at::parallel_for(0, rows, grain, [&](int64_t, int64_t) {
    seen.fetch_or(uint64_t(1) << std::min(at::get_thread_num(), 63));
  });
  return __builtin_popcountll(seen.load());
}

// ------------------------------------------------------------ dense propagation product
// SpectralModulation's dense route: out[b] = P @ x[b] for an N x N matrix P shared by a
// batch of [N, F] blocks, summed over P's non-zero entries only, which the layer hands
// over in CSR form (built once per graph with the operator, not at each call). Skipping
// the zeros is what keeps a NaN or inf of one graph (or of one component of a graph) out
// of every other: a BLAS product multiplies them too, and 0 * inf is NaN. It is also where
// the time goes: a skeleton's P has about 5 non-zeros in a row of 16, so the product does
// a third of a dense one's multiply-adds (graphkan/nn/spectral_modulation.py says when the
// layer takes this route, measured).

template <typename T>
struct MatrixRows {  // CSR: row i's entries are column[start[i]:start[i+1]], value[...]
  const int64_t* start;
  const int64_t* column;
  const T* value;
};

// Output rows [begin, end) of the flattened [batch * N, F] result: each is a sum of the
// rows of its block of x that P's row names, F wide, four vectors at a time (the
// accumulators stay in registers across the row's non-zeros), then one, then scalars.
template <typename T, int L>
inline __attribute__((always_inline)) void matrix_rows(const MatrixRows<T>& m, const T* x,
                                                       T* out, int64_t n, int64_t f,
                                                       int64_t begin, int64_t end) {
  using V = Vec<T, L>;
  for (int64_t r = begin; r < end; ++r) {
    const T* block = x + (r / n) * n * f;
    const int64_t i = r % n, first = m.start[i], last = m.start[i + 1];
    T* o = out + r * f;
    int64_t c = 0;
    for (; c + 4 * L <= f; c += 4 * L) {
      V a0{}, a1{}, a2{}, a3{};
      for (int64_t z = first; z < last; ++z) {
        const T* src = block + m.column[z] * f + c;
        const V v = V{} + m.value[z];
        a0 += v * load<T, L>(src);
        a1 += v * load<T, L>(src + L);
        a2 += v * load<T, L>(src + 2 * L);
        a3 += v * load<T, L>(src + 3 * L);
      }
      store<T, L>(o + c, a0);
      store<T, L>(o + c + L, a1);
      store<T, L>(o + c + 2 * L, a2);
      store<T, L>(o + c + 3 * L, a3);
    }
    for (; c + L <= f; c += L) {
      V a{};
      for (int64_t z = first; z < last; ++z)
        a += (V{} + m.value[z]) * load<T, L>(block + m.column[z] * f + c);
      store<T, L>(o + c, a);
    }
    for (; c < f; ++c) {
      T a = 0;
      for (int64_t z = first; z < last; ++z) a += m.value[z] * block[m.column[z] * f + c];
      o[c] = a;
    }
  }
}

template <typename T>
__attribute__((noinline)) void matrix_rows_baseline(const MatrixRows<T>& m, const T* x, T* out,
                                                    int64_t n, int64_t f, int64_t begin,
                                                    int64_t end) {
  matrix_rows<T, 16 / sizeof(T)>(m, x, out, n, f, begin, end);
}

#ifdef GRAPHKAN_X86
template <typename T>
__attribute__((target("avx2,fma"), noinline)) void matrix_rows_avx2(
    const MatrixRows<T>& m, const T* x, T* out, int64_t n, int64_t f, int64_t begin,
    int64_t end) {
  matrix_rows<T, 32 / sizeof(T)>(m, x, out, n, f, begin, end);
}

template <typename T>
__attribute__((target("avx512f,avx512vl,avx512dq,avx2,fma"), noinline)) void matrix_rows_avx512(
    const MatrixRows<T>& m, const T* x, T* out, int64_t n, int64_t f, int64_t begin,
    int64_t end) {
  matrix_rows<T, 64 / sizeof(T)>(m, x, out, n, f, begin, end);
}
#endif

template <typename T>
void matrix_rows_dispatch(const MatrixRows<T>& m, const T* x, T* out, int64_t n, int64_t f,
                          int64_t begin, int64_t end) {
#ifdef GRAPHKAN_X86
  const int level = isa_level();
  if (level == 2) return matrix_rows_avx512<T>(m, x, out, n, f, begin, end);
  if (level == 1) return matrix_rows_avx2<T>(m, x, out, n, f, begin, end);
#endif
  matrix_rows_baseline<T>(m, x, out, n, f, begin, end);
}

// out[..., i, :] = sum over z in [start[i], start[i+1]) of value[z] * x[..., column[z], :]:
// a CSR matrix (P's non-zeros) times each [N, F] block of x.
torch::Tensor pattern_product(const torch::Tensor& start, const torch::Tensor& column,
                              const torch::Tensor& value, const torch::Tensor& x) {
  TORCH_CHECK(start.dim() == 1 && start.numel() >= 1 && start.scalar_type() == torch::kLong,
              "pattern_product: start must be an int64 vector [N + 1], got ",
              start.scalar_type(), " of shape ", start.sizes());
  const int64_t n = start.numel() - 1;
  TORCH_CHECK(x.dim() >= 2 && x.size(-2) == n, "pattern_product: x must be [..., ", n,
              ", F] for a CSR matrix of ", n, " rows, got ", x.sizes());
  TORCH_CHECK(x.scalar_type() == torch::kFloat || x.scalar_type() == torch::kDouble,
              "pattern_product: x must be float32 or float64, got ", x.scalar_type());
  TORCH_CHECK(value.scalar_type() == x.scalar_type(), "pattern_product: value and x must have ",
              "one dtype, got ", value.scalar_type(), " and ", x.scalar_type());
  TORCH_CHECK(column.scalar_type() == torch::kLong && column.dim() == 1 && value.dim() == 1 &&
                  column.numel() == value.numel(),
              "pattern_product: column (int64) and value must be vectors of one length, got ",
              column.sizes(), " and ", value.sizes());
  const torch::Tensor sc = start.contiguous(), cc = column.contiguous(), vc = value.contiguous();
  const torch::Tensor xc = x.contiguous();
  const int64_t* s = sc.data_ptr<int64_t>();
  const int64_t* c = cc.data_ptr<int64_t>();
  const int64_t nnz = cc.numel();
  // Out-of-range indices would read outside x: refused (O(N + nnz), once per call).
  TORCH_CHECK(s[0] == 0 && s[n] == nnz, "pattern_product: start must run from 0 to ", nnz,
              ", got ", s[0], " to ", s[n]);
  for (int64_t i = 0; i < n; ++i)
    TORCH_CHECK(s[i] <= s[i + 1], "pattern_product: start must not decrease (row ", i, ")");
  for (int64_t z = 0; z < nnz; ++z)
    TORCH_CHECK(c[z] >= 0 && c[z] < n, "pattern_product: column ", c[z], " out of [0, ", n, ")");
  torch::Tensor out = torch::empty_like(xc);
  const int64_t f = x.size(-1), rows = n == 0 || f == 0 ? 0 : xc.numel() / f;
  if (rows == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "pattern_product", [&] {
    const MatrixRows<scalar_t> m{s, c, vc.data_ptr<scalar_t>()};
    const int64_t per_row = std::max<int64_t>(1, f * nnz / std::max<int64_t>(n, 1));
    // At least ~32K multiply-adds per task: starting a thread costs more than a small one.
    const int64_t grain = std::max<int64_t>(1, (int64_t(1) << 15) / per_row);
    const scalar_t* src = xc.data_ptr<scalar_t>();
    scalar_t* dst = out.data_ptr<scalar_t>();
    at::parallel_for(0, rows, grain, [&](int64_t begin, int64_t end) {
      matrix_rows_dispatch<scalar_t>(m, src, dst, n, f, begin, end);
    });
  });
  return out;
}

}  // namespace

// One route in: torch.library operators, called the same way in eager code and under
// torch.compile. Optional tensors are `Tensor?` (None in Python); `options` is the
// Options list above. The operators that take tensors run on CPU tensors only.
// The layer's operators are defined in Python (_SCHEMAS in graphkan/_kernels/__init__.py,
// at `import graphkan`), so that their fake kernels and FLOP formulas exist before this
// library is loaded, lazily, on the first forward; it implements them for the CPU below
// and adds the helpers here.
TORCH_LIBRARY_FRAGMENT(graphkan, m) {
  m.def("release_workspace() -> ()", &release_workspace);
  m.def("workspace_bytes() -> int", &workspace_bytes);
  m.def("set_isa(int level) -> int", &set_isa);
  m.def("set_swapped_products(int mode) -> int", &set_swapped_products);
  m.def("isa() -> int", &isa_in_use_level);
  m.def("option_names() -> str", &option_names);
  m.def("constants() -> str", &constants);
  m.def("parallel_threads(int rows, int grain) -> int", &parallel_threads);
}

TORCH_LIBRARY_IMPL(graphkan, Autograd, m) {
  m.impl("kan_linear_forward", &kan_linear_forward_autograd);
}

TORCH_LIBRARY_IMPL(graphkan, CPU, m) {
  m.impl("kan_linear_forward", &kan_linear_forward);
  m.impl("kan_linear_backward", &kan_linear_backward);
  m.impl("kan_features", &kan_features);
  m.impl("kan_features_grad_x", &kan_features_grad_x);
  m.impl("pattern_product", &pattern_product);
}
