// Fused CPU kernels of graphkan's KANLinear: the per-input feature block
// [silu(x), B_0(x), ..., B_{n-1}(x)] (the base slot is optional) and the gradient of a
// loss with respect to x given the gradient of those features. One pass over the input,
// writing each feature once; exact local Cox-de Boor values (see graphkan/functional).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <limits>
#include <vector>

namespace {

constexpr int kMaxOrder = 7;

template <typename T>
struct Span {
  int64_t j;      // knot span: t_j <= x < t_{j+1} (t_{m-1} itself belongs to span m-2)
  bool inside;    // t_0 <= x <= t_{m-1}
};

template <typename T>
inline T knot(const T* t, int64_t m, int64_t i) {
  // Knots beyond the ends continue the edge spacing; they only feed virtual functions.
  if (i < 0) return t[0] + static_cast<T>(i) * (t[1] - t[0]);
  if (i > m - 1) return t[m - 1] + static_cast<T>(i - m + 1) * (t[m - 1] - t[m - 2]);
  return t[i];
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
template <typename T>
inline void local_basis(const T* t, int64_t m, int64_t j, int k, T x, T* values, T* derivs) {
  T left[kMaxOrder + 1], right[kMaxOrder + 1], lower[kMaxOrder + 1];
  values[0] = T(1);
  for (int level = 1; level <= k; ++level) {
    left[level] = x - knot(t, m, j + 1 - level);
    right[level] = knot(t, m, j + level) - x;
    if (level == k && derivs != nullptr)
      for (int q = 0; q < k; ++q) lower[q] = values[q];
    T saved = T(0);
    for (int r = 0; r < level; ++r) {
      T temp = values[r] / (right[r + 1] + left[level - r]);
      values[r] = saved + right[r + 1] * temp;
      saved = left[level - r] * temp;
    }
    values[level] = saved;
  }
  if (derivs == nullptr) return;
  if (k == 0) { derivs[0] = T(0); return; }
  for (int q = 0; q <= k; ++q) {
    int64_t i = j - k + q;
    T d = T(0);
    if (q >= 1) d += lower[q - 1] / (knot(t, m, i + k) - knot(t, m, i));
    if (q <= k - 1) d -= lower[q] / (knot(t, m, i + k + 1) - knot(t, m, i + 1));
    derivs[q] = d * static_cast<T>(k);
  }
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

// Fast path for cubic splines on uniform grids, one row at a time in two phases: a
// branch-free pass that the compiler vectorises, computing each input's span and its four
// weights (or their x-derivatives), then the scattered writes. On a uniform grid the
// position on the grid, clamped to [0, m - 1], gives exactly zero real bases (and
// derivatives) beyond the ends, so no inside test is needed; NaN inputs are handled by
// the caller.
template <typename T>
__attribute__((noinline)) void cubic_weights(
    const T* __restrict x, const T* __restrict t0, const T* __restrict inv_h,
    const T* __restrict lo, const T* __restrict hi, int32_t* __restrict first,
    T* __restrict w0, T* __restrict w1, T* __restrict w2, T* __restrict w3, int64_t in,
    T last, int32_t last_span, bool clamp, bool derivative) {
  for (int64_t p = 0; p < in; ++p) {
    T xv = x[p];
    if (clamp) xv = xv < lo[p] ? lo[p] : (xv > hi[p] ? hi[p] : xv);
    T pos = (xv - t0[p]) * inv_h[p];
    pos = pos > T(0) ? pos : T(0);  // also maps NaN to 0
    pos = pos < last ? pos : last;
    int32_t span = static_cast<int32_t>(pos);
    span = span < last_span ? span : last_span;
    const T u = pos - static_cast<T>(span);
    const T v = T(1) - u, u2 = u * u, v2 = v * v;
    first[p] = span - 3;
    if (!derivative) {
      const T a = v2 * v * T(1.0 / 6.0), d = u2 * u * T(1.0 / 6.0);
      const T b = u2 * (T(0.5) * u - T(1)) + T(2.0 / 3.0);
      w0[p] = a; w1[p] = b; w2[p] = T(1) - a - b - d; w3[p] = d;
    } else {
      const T a = -T(0.5) * v2 * inv_h[p], d = T(0.5) * u2 * inv_h[p];
      const T b = u * (T(1.5) * u - T(2)) * inv_h[p];
      w0[p] = a; w1[p] = b; w2[p] = -(a + b + d); w3[p] = d;
    }
  }
}

template <typename T>
struct CubicRow {
  std::vector<T> t0, inv_h, lo, hi, w0, w1, w2, w3;
  std::vector<int32_t> first;
  int64_t in, m;
  CubicRow(const T* grid, int64_t in_, int64_t m_)
      : t0(in_), inv_h(in_), lo(in_), hi(in_), w0(in_), w1(in_), w2(in_), w3(in_), first(in_),
        in(in_), m(m_) {
    for (int64_t p = 0; p < in; ++p) {
      const T* t = grid + p * m;
      t0[p] = t[0];
      inv_h[p] = T(1) / (t[1] - t[0]);
      lo[p] = t[3];
      hi[p] = t[m - 4];
    }
  }
  void compute(const T* x, bool clamp, bool derivative) {
    cubic_weights<T>(x, t0.data(), inv_h.data(), lo.data(), hi.data(), first.data(), w0.data(),
                     w1.data(), w2.data(), w3.data(), in, static_cast<T>(m - 1),
                     static_cast<int32_t>(m - 2), clamp, derivative);
  }
};

template <typename T>
void features_impl(const T* x, const T* grid, const T* base, T* out, int64_t rows, int64_t in,
                   int64_t m, int k, bool uniform, bool clamp) {
  const int64_t n = m - k - 1;
  const int64_t width = n + (base != nullptr ? 1 : 0);
  const int64_t offset = base != nullptr ? 1 : 0;
  if (uniform && k == 3) {
    at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
      CubicRow<T> row(grid, in, m);
      for (int64_t r = begin; r < end; ++r) {
        const T* xr = x + r * in;
        row.compute(xr, clamp, false);
        T* dst = out + r * in * width;
        std::fill(dst, dst + in * width, T(0));
        for (int64_t p = 0; p < in; ++p) {
          T* cell = dst + p * width;
          if (base != nullptr) cell[0] = base[r * in + p];
          cell += offset;
          const int64_t first = row.first[p];
          const T w[4] = {row.w0[p], row.w1[p], row.w2[p], row.w3[p]};
          if (first >= 0 && first + 3 < n) {
            cell[first] = w[0]; cell[first + 1] = w[1]; cell[first + 2] = w[2];
            cell[first + 3] = w[3];
          } else {
            for (int q = 0; q < 4; ++q)
              if (first + q >= 0 && first + q < n) cell[first + q] = w[q];
          }
          if (std::isnan(xr[p]))
            for (int64_t i = 0; i < n; ++i) cell[i] = std::numeric_limits<T>::quiet_NaN();
        }
      }
    });
    return;
  }
  at::parallel_for(0, rows, 64, [&](int64_t begin, int64_t end) {
    T values[kMaxOrder + 1];
    for (int64_t r = begin; r < end; ++r) {
      for (int64_t p = 0; p < in; ++p) {
        const T* t = grid + p * m;
        T xv = x[r * in + p];
        T* dst = out + (r * in + p) * width;
        if (base != nullptr) *dst++ = base[r * in + p];
        if (clamp) xv = std::min(std::max(xv, t[k]), t[m - k - 1]);
        for (int64_t i = 0; i < n; ++i) dst[i] = T(0);
        if (std::isnan(xv)) {
          for (int64_t i = 0; i < n; ++i) dst[i] = std::numeric_limits<T>::quiet_NaN();
          continue;
        }
        int64_t j;
        if (!evaluate(t, m, k, uniform, xv, &j, values, static_cast<T*>(nullptr))) continue;
        for (int q = 0; q <= k; ++q) {
          const int64_t i = j - k + q;
          if (i >= 0 && i < n) dst[i] = values[q];
        }
      }
    }
  });
}

template <typename T>
void grad_x_impl(const T* x, const T* grid, const T* grad, const T* base_grad, T* out,
                 int64_t rows, int64_t in, int64_t m, int k, bool uniform, bool clamp) {
  const int64_t n = m - k - 1;
  const int64_t width = n + (base_grad != nullptr ? 1 : 0);
  const int64_t offset = base_grad != nullptr ? 1 : 0;
  if (uniform && k == 3) {
    at::parallel_for(0, rows, 16, [&](int64_t begin, int64_t end) {
      CubicRow<T> row(grid, in, m);
      for (int64_t r = begin; r < end; ++r) {
        const T* xr = x + r * in;
        row.compute(xr, clamp, true);
        for (int64_t p = 0; p < in; ++p) {
          const T* g = grad + (r * in + p) * width;
          T acc = base_grad != nullptr ? g[0] * base_grad[r * in + p] : T(0);
          g += offset;
          const bool clamped = clamp && (xr[p] < row.lo[p] || xr[p] > row.hi[p]);
          const int64_t first = row.first[p];
          const T w[4] = {row.w0[p], row.w1[p], row.w2[p], row.w3[p]};
          if (!clamped) {
            if (first >= 0 && first + 3 < n) {
              acc += g[first] * w[0] + g[first + 1] * w[1] + g[first + 2] * w[2] +
                     g[first + 3] * w[3];
            } else {
              for (int q = 0; q < 4; ++q)
                if (first + q >= 0 && first + q < n) acc += g[first + q] * w[q];
            }
          }
          out[r * in + p] = std::isnan(xr[p]) ? std::numeric_limits<T>::quiet_NaN() : acc;
        }
      }
    });
    return;
  }
  at::parallel_for(0, rows, 64, [&](int64_t begin, int64_t end) {
    T values[kMaxOrder + 1], derivs[kMaxOrder + 1];
    for (int64_t r = begin; r < end; ++r) {
      for (int64_t p = 0; p < in; ++p) {
        const T* t = grid + p * m;
        const T xv = x[r * in + p];
        const T* g = grad + (r * in + p) * width;
        T acc = T(0);
        if (base_grad != nullptr) acc = *g++ * base_grad[r * in + p];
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
            if (i >= 0 && i < n) acc += g[i] * derivs[q];
          }
        }
        out[r * in + p] = acc;
      }
    }
  });
}

void check(const torch::Tensor& x, const torch::Tensor& grid, int64_t order) {
  TORCH_CHECK(x.dim() == 2 && grid.dim() == 2 && x.size(1) == grid.size(0),
              "kan_features: x (rows, in) and grid (in, m) expected");
  TORCH_CHECK(x.is_contiguous() && grid.is_contiguous(), "kan_features: contiguous inputs expected");
  TORCH_CHECK(x.scalar_type() == grid.scalar_type(), "kan_features: x and grid dtypes differ");
  TORCH_CHECK(order >= 0 && order <= kMaxOrder, "kan_features: order must be in [0, 7]");
  TORCH_CHECK(grid.size(1) >= order + 2, "kan_features: too few knots");
}

}  // namespace

// base: the base activation's values (rows, in) for the leading slot, or an empty tensor.
torch::Tensor kan_features(torch::Tensor x, torch::Tensor grid, torch::Tensor base, int64_t order,
                           bool uniform, bool clamp) {
  check(x, grid, order);
  const bool has_base = base.dim() == 2;  // an empty 1-D tensor means no base slot
  TORCH_CHECK(!has_base || (base.sizes() == x.sizes() && base.is_contiguous() &&
                            base.scalar_type() == x.scalar_type()),
              "kan_features: base must match x");
  const int64_t rows = x.size(0), in = x.size(1), m = grid.size(1);
  const int64_t width = m - order - 1 + (has_base ? 1 : 0);
  auto out = torch::empty({rows, in * width}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_features", [&] {
    features_impl<scalar_t>(x.data_ptr<scalar_t>(), grid.data_ptr<scalar_t>(),
                            has_base ? base.data_ptr<scalar_t>() : nullptr,
                            out.data_ptr<scalar_t>(), rows, in, m, static_cast<int>(order),
                            uniform, clamp);
  });
  return out;
}

// base_grad: d base(x) / dx (rows, in) when the block has a base slot, or an empty tensor.
torch::Tensor kan_features_grad_x(torch::Tensor x, torch::Tensor grid, torch::Tensor grad,
                                  torch::Tensor base_grad, int64_t order, bool uniform,
                                  bool clamp) {
  check(x, grid, order);
  const bool has_base = base_grad.dim() == 2;
  const int64_t rows = x.size(0), in = x.size(1), m = grid.size(1);
  const int64_t width = m - order - 1 + (has_base ? 1 : 0);
  TORCH_CHECK(grad.is_contiguous() && grad.numel() == rows * in * width &&
                  grad.scalar_type() == x.scalar_type(),
              "kan_features_grad_x: grad of shape (rows, in * width) expected");
  TORCH_CHECK(!has_base || (base_grad.sizes() == x.sizes() && base_grad.is_contiguous() &&
                            base_grad.scalar_type() == x.scalar_type()),
              "kan_features_grad_x: base_grad must match x");
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "kan_features_grad_x", [&] {
    grad_x_impl<scalar_t>(x.data_ptr<scalar_t>(), grid.data_ptr<scalar_t>(),
                          grad.data_ptr<scalar_t>(),
                          has_base ? base_grad.data_ptr<scalar_t>() : nullptr,
                          out.data_ptr<scalar_t>(), rows, in, m, static_cast<int>(order),
                          uniform, clamp);
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("kan_features", &kan_features, "KAN feature block [silu(x), B(x)] (CPU)");
  m.def("kan_features_grad_x", &kan_features_grad_x, "d loss / d x from d loss / d features");
}
