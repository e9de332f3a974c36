// CPU kernels for uloc's Mamba mixer, each a forward and a hand-written backward, registered as
// torch ops by uloc.models.mamba.kernel (which builds this file on first use with the C++
// compiler that torch.compile needs on CPU, plus ninja; uloc falls back to pure PyTorch when the
// build fails):
//   uloc_scan::fwd / bwd              the selective scan's core (selective_scan_ref's semantics
//                                     without skip, gate and softplus):
//       h_t = exp(delta_t * A) * h_{t-1} + (delta_t u_t) B_t,  y_t = h_t . C_t
//       u, delta (B, L, D); A (D, N); B, C (B, L, N)
//   uloc_scan::gated_fwd / gated_bwd  the mixer's whole scan: delta = softplus(dt + delta_bias),
//       y_t = (h_t . C_t + D u_t) * silu(z_t)
//   uloc_scan::conv_silu / conv_silu_bwd  the mixer's causal depthwise conv + SiLU
//
// Layout: one task per (batch row, chunk of W channels); the W channels are the SIMD lanes (GCC /
// Clang vector extensions, so the compiler maps them onto whatever SIMD the CPU has), every sum
// over the N states is a lane-wise accumulation and the state tile (N vectors) stays in
// registers / L1. Nothing of size (B, L, D, N) is ever stored: the backward recomputes a chunk's
// states (L x N vectors) into a thread-local buffer and runs the reverse scan on it. Sums over
// the batch are kept per batch row and added afterwards, so results do not depend on threading.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

// Lanes (channels) per task: one register of float. 16 with AVX-512; 8 on x86-64 without it
// (AVX2), where GCC does not split 64-byte vectors into two registers well: with 16 lanes the
// scan ran several times slower on an AVX2 CPU (benchmarks/mamba_speed.py). The lanes are
// independent channels, so W changes only the order of the final sums over lanes in the backward
// (dB, dC), at float rounding. Other CPUs keep 16.
#if defined(__AVX512F__) || !defined(__x86_64__)
constexpr int64_t W = 16;
#else
constexpr int64_t W = 8;
#endif

template <typename T>
struct Lanes {
  typedef T type __attribute__((vector_size(W * sizeof(T))));
};
template <typename T>
using Vec = typename Lanes<T>::type;
typedef std::int32_t VecI __attribute__((vector_size(W * sizeof(std::int32_t))));

// exp of the decays exp(delta * A), lane-wise. float: Cephes' expf (reduction by the nearest
// multiple of ln 2, in two parts; a degree-6 polynomial; the exponent put in by integer
// arithmetic; ~1 ulp on [-87.3, 88.3], clamped outside, so exp(x < -87.3) gives 1e-38 instead of
// a denormal or 0). libm's expf is one scalar call per element (a scan several times slower).
// double (float64 models, tests): std::exp per lane.
inline Vec<float> exp_lanes(Vec<float> x) {
  using V = Vec<float>;
  const V lo = V{} - 87.3f, hi = V{} + 88.3f;
  x = x < lo ? lo : x;
  x = x > hi ? hi : x;
  // n = round(x / ln 2): adding and subtracting 1.5 * 2^23 rounds to an integer (|x / ln 2| < 128)
  const V fx = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  const VecI n = __builtin_convertvector(fx, VecI);
  x = x - fx * 0.693359375f;
  x = x + fx * 2.12194440e-4f;
  const V z = x * x;
  V y = V{} + 1.9875691500e-4f;
  y = y * x + 1.3981999507e-3f;
  y = y * x + 8.3334519073e-3f;
  y = y * x + 4.1665795894e-2f;
  y = y * x + 1.6666665459e-1f;
  y = y * x + 5.0000001201e-1f;
  y = y * z + x + 1.0f;
  const VecI bits = (n + 127) << 23;  // 2^n
  V scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return y * scale;
}

inline Vec<double> exp_lanes(Vec<double> x) {
  for (int64_t w = 0; w < W; ++w) x[w] = std::exp(x[w]);
  return x;
}

// W lanes of a (B, L, D) row from src: the first wn, zeros after (padding lanes, with delta and
// du zero there, stay exactly zero through the scan)
template <typename T>
inline Vec<T> load(const T* src, int64_t wn) {
  Vec<T> v{};
  if (wn == W) {
    std::memcpy(&v, src, sizeof(v));
  } else {
    for (int64_t w = 0; w < wn; ++w) v[w] = src[w];
  }
  return v;
}

template <typename T>
inline void store(T* dst, const Vec<T>& v, int64_t wn) {
  if (wn == W) {
    std::memcpy(dst, &v, sizeof(v));
  } else {
    for (int64_t w = 0; w < wn; ++w) dst[w] = v[w];
  }
}

// The chunk's A transposed: at[n] = A[d0 + w, n] over the lanes w
template <typename T>
void load_a(const T* A, int64_t N, int64_t d0, int64_t wn, Vec<T>* at) {
  for (int64_t n = 0; n < N; ++n) {
    at[n] = Vec<T>{};
    for (int64_t w = 0; w < wn; ++w) at[n][w] = A[(d0 + w) * N + n];
  }
}

inline Vec<float> sigmoid_lanes(Vec<float> x) { return 1.0f / (1.0f + exp_lanes(-x)); }
inline Vec<double> sigmoid_lanes(Vec<double> x) { return 1.0 / (1.0 + exp_lanes(-x)); }

// softplus(x) = max(x, 0) + log1p(v) with v = exp(-|x|) in (0, 1], and sigmoid(x) from the same v.
// log1p(v) = 2 atanh(s) = 2 (s + s^3/3 + s^5/5 + ...), s = v / (2 + v) in (0, 1/3]: eight terms
// reach float precision, with no cancellation for small v.
inline Vec<float> softplus_lanes(Vec<float> x, Vec<float>* sigmoid) {
  using V = Vec<float>;
  const V v = exp_lanes(x < 0 ? x : -x), s = v / (2.0f + v), s2 = s * s;
  V p = V{} + (1.0f / 15);
  p = p * s2 + (1.0f / 13);
  p = p * s2 + (1.0f / 11);
  p = p * s2 + (1.0f / 9);
  p = p * s2 + (1.0f / 7);
  p = p * s2 + (1.0f / 5);
  p = p * s2 + (1.0f / 3);
  p = p * s2 + 1.0f;
  if (sigmoid != nullptr) {
    const V r = 1.0f / (1.0f + v);
    *sigmoid = x >= 0 ? r : v * r;
  }
  return (x > 0 ? x : 0.0f) + 2.0f * s * p;
}

inline Vec<double> softplus_lanes(Vec<double> x, Vec<double>* sigmoid) {
  if (sigmoid != nullptr) *sigmoid = sigmoid_lanes(x);
  for (int64_t w = 0; w < W; ++w) x[w] = std::max(x[w], 0.0) + std::log1p(std::exp(-std::abs(x[w])));
  return x;
}

// The scan's operands. Core op: delta given (already softplus'ed), no skip, no gate. Gated op
// (the Mamba mixer): delta = softplus(dt + dt_bias), y = (C . h + Dskip u) * silu(z).
// u, dt, gy contiguous (B, L, D); A contiguous (D, N); B, C, z: unit stride in the last dim, any
// batch / step strides (views into x_proj's and in_proj's outputs).
template <typename T>
struct Ops {
  const T *u, *dt, *A, *B, *C;
  int64_t sBb, sBl, sCb, sCl;
  const T *bias = nullptr, *Dskip = nullptr, *z = nullptr;  // gated op only
  int64_t szb = 0, szl = 0;
  int64_t Bsz, L, D, N;
};

// per chunk: delta, u (and sigmoid(dt + bias), the softplus' derivative, when sg is given)
template <typename T>
void prologue(const Ops<T>& o, int64_t b, int64_t d0, int64_t wn, Vec<T>* dl, Vec<T>* uu, Vec<T>* sg) {
  const int64_t off = b * o.L * o.D + d0;
  const Vec<T> bias = o.bias != nullptr ? load(o.bias + d0, wn) : Vec<T>{};
  for (int64_t t = 0; t < o.L; ++t) {
    uu[t] = load(o.u + off + t * o.D, wn);
    const Vec<T> x = load(o.dt + off + t * o.D, wn);
    if (o.bias == nullptr) {
      dl[t] = x;
    } else {
      dl[t] = softplus_lanes(x + bias, sg != nullptr ? sg + t : nullptr);
    }
    if (wn < W)
      for (int64_t w = wn; w < W; ++w) dl[t][w] = 0;  // padding lanes stay zero through the scan
  }
}

// The states of one chunk: core[t] = C_t . h_t; hs/as given: keeps the states and decays
template <typename T>
void states(const Ops<T>& o, int64_t b, const Vec<T>* dl, const Vec<T>* uu, const Vec<T>* at, Vec<T>* h,
            Vec<T>* core, Vec<T>* hs, Vec<T>* as) {
  const int64_t N = o.N;
  for (int64_t n = 0; n < N; ++n) h[n] = Vec<T>{};
  for (int64_t t = 0; t < o.L; ++t) {
    const Vec<T> du = dl[t] * uu[t];
    const T *bt = o.B + b * o.sBb + t * o.sBl, *ct = o.C + b * o.sCb + t * o.sCl;
    Vec<T> acc{};
    if (hs != nullptr) {
      for (int64_t n = 0; n < N; ++n) {
        const Vec<T> a = exp_lanes(dl[t] * at[n]);
        h[n] = a * h[n] + du * bt[n];
        acc += h[n] * ct[n];
        hs[t * N + n] = h[n];
        as[t * N + n] = a;
      }
    } else {
      for (int64_t n = 0; n < N; ++n) {
        h[n] = exp_lanes(dl[t] * at[n]) * h[n] + du * bt[n];
        acc += h[n] * ct[n];
      }
    }
    core[t] = acc;
  }
}

template <typename T>
void forward_tasks(const Ops<T>& o, int64_t begin, int64_t end, T* py) {
  const int64_t chunks = (o.D + W - 1) / W, L = o.L;
  std::vector<Vec<T>> buf(2 * o.N + 3 * L);
  Vec<T> *h = buf.data(), *at = h + o.N, *dl = at + o.N, *uu = dl + L, *core = uu + L;
  for (int64_t i = begin; i < end; ++i) {
    const int64_t b = i / chunks, d0 = (i % chunks) * W, wn = std::min(W, o.D - d0);
    load_a(o.A, o.N, d0, wn, at);
    prologue(o, b, d0, wn, dl, uu, static_cast<Vec<T>*>(nullptr));
    states(o, b, dl, uu, at, h, core, static_cast<Vec<T>*>(nullptr), static_cast<Vec<T>*>(nullptr));
    const Vec<T> Dv = o.Dskip != nullptr ? load(o.Dskip + d0, wn) : Vec<T>{};
    for (int64_t t = 0; t < L; ++t) {
      Vec<T> y = core[t];
      if (o.z != nullptr) {
        const Vec<T> z = load(o.z + b * o.szb + t * o.szl + d0, wn);
        y = (y + Dv * uu[t]) * (z * sigmoid_lanes(z));
      }
      store(py + (b * L + t) * o.D + d0, y, wn);
    }
  }
}

// Gradient outputs; the gated ones (gz, gDskip_rows, gbias_rows) only for the gated op. Sums over
// the batch (gA, gDskip, gbias) are kept per batch row and summed after: deterministic.
template <typename T>
struct Grads {
  T *gu, *gdt, *gA_rows, *gB, *gC;  // gB, gC contiguous (B, L, N); gA_rows (B, N, D)
  T *gz = nullptr, *gD_rows = nullptr, *gbias_rows = nullptr;  // (B, L, D), (B, D), (B, D)
};

// Backward for batch rows [begin, end). With g_t = dL/dh_t = gc_t C_t + a_{t+1} g_{t+1}, gc_t the
// gradient of C_t . h_t (gy_t, or gy_t silu(z_t) for the gated op):
//   dC_t = sum_d gc_t h_t;  d(du)_t = sum_n g_t B_t;  dB_t = sum_d g_t du_t;
//   w_t = g_t a_t h_{t-1};  d(delta)_t = sum_n w_t A + d(du)_t u_t;  dA = sum_{b,t} w_t delta_t;
// gated: dz_t = gy_t (C_t . h_t + Dskip u_t) silu'(z_t); dDskip = sum gc_t u_t; du_t += gc_t Dskip;
//        d(dt)_t = d(delta)_t sigmoid(dt_t + bias); dbias = sum_{b,t} d(dt)_t.
template <typename T>
void backward_rows(const Ops<T>& o, const T* pg, const Grads<T>& g, int64_t begin, int64_t end) {
  using V = Vec<T>;
  const int64_t N = o.N, L = o.L, D = o.D, chunks = (D + W - 1) / W, seq = L * N;
  const bool gated = o.z != nullptr;
  std::vector<V> buf(4 * N + 4 * seq + 5 * L + 1);
  V *h = buf.data(), *at = h + N, *gh = at + N, *gA = gh + N;
  V *hs = gA + N, *as = hs + seq, *gBacc = as + seq, *gCacc = gBacc + seq;
  V *dl = gCacc + seq, *uu = dl + L, *sg = uu + L, *core = sg + L, *gc = core + L;
  V* zero = gc + L;  // h_{-1}
  *zero = V{};
  for (int64_t b = begin; b < end; ++b) {
    std::fill(gBacc, gBacc + 2 * seq, V{});  // gBacc and gCacc: sums over the chunks' lanes
    const T *bb = o.B + b * o.sBb, *cb = o.C + b * o.sCb;
    for (int64_t c = 0; c < chunks; ++c) {
      const int64_t d0 = c * W, wn = std::min(W, D - d0), off = b * L * D + d0;
      load_a(o.A, N, d0, wn, at);
      prologue(o, b, d0, wn, dl, uu, gated ? sg : static_cast<V*>(nullptr));
      states(o, b, dl, uu, at, h, core, hs, as);
      const V Dv = gated ? load(o.Dskip + d0, wn) : V{};
      V gDv{}, gbv{};
      for (int64_t t = 0; t < L; ++t) {  // the gate: gc_t, and dz_t
        const V gy = load(pg + off + t * D, wn);
        if (gated) {
          const V z = load(o.z + b * o.szb + t * o.szl + d0, wn), s = sigmoid_lanes(z);
          store(g.gz + off + t * D, gy * (core[t] + Dv * uu[t]) * (s * (1 + z * (1 - s))), wn);
          gc[t] = gy * (z * s);
          gDv += gc[t] * uu[t];
        } else {
          gc[t] = gy;
        }
      }
      std::fill(gh, gh + 2 * N, V{});  // gh and gA
      for (int64_t t = L - 1; t >= 0; --t) {
        const V du = dl[t] * uu[t], gy = gc[t];
        const T *bt = bb + t * o.sBl, *ct = cb + t * o.sCl;
        const V* hp = t > 0 ? hs + (t - 1) * N : nullptr;
        V gdu{}, gd{};
        for (int64_t n = 0; n < N; ++n) {
          const int64_t k = t * N + n;
          const V gn = gh[n] + gy * ct[n];
          gCacc[k] += gy * hs[k];
          gdu += gn * bt[n];
          gBacc[k] += gn * du;
          const V ga = gn * as[k];
          const V wv = ga * (hp != nullptr ? hp[n] : *zero);
          gd += wv * at[n];
          gA[n] += wv * dl[t];
          gh[n] = ga;
        }
        V gdelta = gd + gdu * uu[t];
        if (gated) {
          gdelta *= sg[t];  // now d(dt)
          gbv += gdelta;
        }
        store(g.gu + off + t * D, gdu * dl[t] + gy * Dv, wn);
        store(g.gdt + off + t * D, gdelta, wn);
      }
      for (int64_t n = 0; n < N; ++n) store(g.gA_rows + (b * N + n) * D + d0, gA[n], wn);
      if (gated) {
        store(g.gD_rows + b * D + d0, gDv, wn);
        store(g.gbias_rows + b * D + d0, gbv, wn);
      }
    }
    for (int64_t k = 0; k < seq; ++k) {  // k = t * N + n
      T sb = 0, sc = 0;
      for (int64_t w = 0; w < W; ++w) {
        sb += gBacc[k][w];
        sc += gCacc[k][w];
      }
      g.gB[b * seq + k] = sb;
      g.gC[b * seq + k] = sc;
    }
  }
}

void check_rows(const at::Tensor& t, const at::Tensor& u, int64_t last, const char* what) {
  TORCH_CHECK(t.dim() == 3 && t.size(0) == u.size(0) && t.size(1) == u.size(1) && t.size(2) == last &&
                  t.stride(2) == 1 && t.device().is_cpu() && t.scalar_type() == u.scalar_type(),
              "uloc scan: ", what, " must be (B, L, ", last, ") with unit stride in the last dimension");
}

void check_vec(const at::Tensor& t, const at::Tensor& u, int64_t n, const char* what) {
  TORCH_CHECK(t.dim() == 1 && t.size(0) == n && t.is_contiguous() && t.device().is_cpu() && t.scalar_type() == u.scalar_type(),
              "uloc scan: ", what, " must be contiguous (", n, ")");
}

template <typename T>
Ops<T> make_ops(const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A, const at::Tensor& Bm,
                const at::Tensor& Cm) {
  TORCH_CHECK(u.dim() == 3 && u.is_contiguous() && u.device().is_cpu(), "uloc scan: u must be contiguous (B, L, D) on CPU");
  TORCH_CHECK(dt.sizes() == u.sizes() && dt.is_contiguous() && dt.scalar_type() == u.scalar_type(),
              "uloc scan: delta must be contiguous and shaped like u");
  TORCH_CHECK(A.dim() == 2 && A.size(0) == u.size(2) && A.is_contiguous() && A.scalar_type() == u.scalar_type(),
              "uloc scan: A must be contiguous (D, N)");
  check_rows(Bm, u, A.size(1), "B");
  check_rows(Cm, u, A.size(1), "C");
  Ops<T> o{u.data_ptr<T>(), dt.data_ptr<T>(), A.data_ptr<T>(), Bm.data_ptr<T>(), Cm.data_ptr<T>(),
           Bm.stride(0), Bm.stride(1), Cm.stride(0), Cm.stride(1)};
  o.Bsz = u.size(0);
  o.L = u.size(1);
  o.D = u.size(2);
  o.N = A.size(1);
  return o;
}

template <typename T>
void add_gate(Ops<T>& o, const at::Tensor& u, const at::Tensor& Dskip, const at::Tensor& z, const at::Tensor& bias) {
  check_vec(Dskip, u, o.D, "D");
  check_vec(bias, u, o.D, "delta_bias");
  check_rows(z, u, o.D, "z");
  o.Dskip = Dskip.data_ptr<T>();
  o.bias = bias.data_ptr<T>();
  o.z = z.data_ptr<T>();
  o.szb = z.stride(0);
  o.szl = z.stride(1);
}

at::Tensor scan_forward(const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A, const at::Tensor& Bm,
                        const at::Tensor& Cm, const at::Tensor* Dskip, const at::Tensor* z, const at::Tensor* bias) {
  auto y = at::empty_like(u);
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "uloc_scan_fwd", [&] {
    auto o = make_ops<scalar_t>(u, dt, A, Bm, Cm);
    if (z != nullptr) add_gate(o, u, *Dskip, *z, *bias);
    at::parallel_for(0, o.Bsz * ((o.D + W - 1) / W), 1, [&](int64_t begin, int64_t end) {
      forward_tasks<scalar_t>(o, begin, end, y.data_ptr<scalar_t>());
    });
  });
  return y;
}

std::vector<at::Tensor> scan_backward(const at::Tensor& gy, const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A,
                                      const at::Tensor& Bm, const at::Tensor& Cm, const at::Tensor* Dskip,
                                      const at::Tensor* z, const at::Tensor* bias) {
  TORCH_CHECK(gy.sizes() == u.sizes() && gy.is_contiguous() && gy.scalar_type() == u.scalar_type(),
              "uloc scan: grad_y must be contiguous and shaped like u");
  const int64_t Bsz = u.size(0), L = u.size(1), D = u.size(2), N = A.size(1);
  auto opts = u.options();
  auto gu = at::empty_like(u), gdt = at::empty_like(u), gA_rows = at::empty({Bsz, N, D}, opts);
  auto gB = at::empty({Bsz, L, N}, opts), gC = at::empty({Bsz, L, N}, opts);
  at::Tensor gz, gD_rows, gb_rows;
  if (z != nullptr) {
    gz = at::empty_like(u);
    gD_rows = at::empty({Bsz, D}, opts);
    gb_rows = at::empty({Bsz, D}, opts);
  }
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "uloc_scan_bwd", [&] {
    auto o = make_ops<scalar_t>(u, dt, A, Bm, Cm);
    Grads<scalar_t> g{gu.data_ptr<scalar_t>(), gdt.data_ptr<scalar_t>(), gA_rows.data_ptr<scalar_t>(),
                      gB.data_ptr<scalar_t>(), gC.data_ptr<scalar_t>()};
    if (z != nullptr) {
      add_gate(o, u, *Dskip, *z, *bias);
      g.gz = gz.data_ptr<scalar_t>();
      g.gD_rows = gD_rows.data_ptr<scalar_t>();
      g.gbias_rows = gb_rows.data_ptr<scalar_t>();
    }
    at::parallel_for(0, Bsz, 1, [&](int64_t begin, int64_t end) {
      backward_rows<scalar_t>(o, gy.data_ptr<scalar_t>(), g, begin, end);
    });
  });
  std::vector<at::Tensor> out{gu, gdt, gA_rows.sum(0).t().contiguous(), gB, gC};
  if (z != nullptr) {
    out.push_back(gD_rows.sum(0));
    out.push_back(gz);
    out.push_back(gb_rows.sum(0));
  }
  return out;
}

at::Tensor scan_fwd(const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A, const at::Tensor& Bm,
                    const at::Tensor& Cm) {
  return scan_forward(u, delta, A, Bm, Cm, nullptr, nullptr, nullptr);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> scan_bwd(
    const at::Tensor& gy, const at::Tensor& u, const at::Tensor& delta, const at::Tensor& A, const at::Tensor& Bm,
    const at::Tensor& Cm) {
  auto g = scan_backward(gy, u, delta, A, Bm, Cm, nullptr, nullptr, nullptr);
  return {g[0], g[1], g[2], g[3], g[4]};
}

at::Tensor gated_fwd(const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A, const at::Tensor& Bm,
                     const at::Tensor& Cm, const at::Tensor& Dskip, const at::Tensor& z, const at::Tensor& bias) {
  return scan_forward(u, dt, A, Bm, Cm, &Dskip, &z, &bias);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> gated_bwd(
    const at::Tensor& gy, const at::Tensor& u, const at::Tensor& dt, const at::Tensor& A, const at::Tensor& Bm,
    const at::Tensor& Cm, const at::Tensor& Dskip, const at::Tensor& z, const at::Tensor& bias) {
  auto g = scan_backward(gy, u, dt, A, Bm, Cm, &Dskip, &z, &bias);
  return {g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7]};
}

// ---- causal depthwise conv + SiLU, the mixer's input path ----------------------------------
// x (B, L, C) with unit stride over C (a view into in_proj's output is fine), w (K, C) with
// w[K-1] the tap of the current step, bias (C):  pre_t = bias + sum_j w[K-1-j] x_{t-j} (t-j >= 0),
// out_t = silu(pre_t) = pre_t * sigmoid(pre_t).

// the pre-activations of one chunk of one batch row, (L) vectors
template <typename T>
void conv_pre(const T* x, int64_t sx, const T* w, const T* bias, int64_t L, int64_t K, int64_t C,
              int64_t c0, int64_t wn, Vec<T>* pre) {
  const Vec<T> bv = load(bias + c0, wn);
  for (int64_t t = 0; t < L; ++t) {
    Vec<T> acc = bv;
    for (int64_t j = 0; j < K && j <= t; ++j) acc += load(w + (K - 1 - j) * C + c0, wn) * load(x + (t - j) * sx, wn);
    pre[t] = acc;
  }
}

void check_conv(const at::Tensor& x, const at::Tensor& w, const at::Tensor& bias) {
  TORCH_CHECK(x.dim() == 3 && x.stride(2) == 1 && x.device().is_cpu(), "uloc conv: x must be (B, L, C), unit stride over C");
  TORCH_CHECK(w.dim() == 2 && w.size(1) == x.size(2) && w.is_contiguous() && w.scalar_type() == x.scalar_type(),
              "uloc conv: w must be contiguous (K, C)");
  TORCH_CHECK(bias.dim() == 1 && bias.size(0) == x.size(2) && bias.is_contiguous() && bias.scalar_type() == x.scalar_type(),
              "uloc conv: bias must be contiguous (C)");
}

template <typename T>
void conv_fwd_rows(int64_t begin, int64_t end, const T* px, int64_t sb, int64_t sl, const T* pw, const T* pb, T* po,
                   int64_t L, int64_t K, int64_t C) {
  const int64_t chunks = (C + W - 1) / W;
  std::vector<Vec<T>> pre(L);
  for (int64_t i = begin; i < end; ++i) {
    const int64_t b = i / chunks, c0 = (i % chunks) * W, wn = std::min(W, C - c0);
    conv_pre(px + b * sb + c0, sl, pw, pb, L, K, C, c0, wn, pre.data());
    for (int64_t t = 0; t < L; ++t) store(po + (b * L + t) * C + c0, pre[t] * sigmoid_lanes(pre[t]), wn);
  }
}

at::Tensor conv_silu_fwd(const at::Tensor& x, const at::Tensor& w, const at::Tensor& bias) {
  check_conv(x, w, bias);
  const int64_t Bsz = x.size(0), L = x.size(1), C = x.size(2), K = w.size(0);
  auto out = at::empty({Bsz, L, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "uloc_conv_fwd", [&] {
    at::parallel_for(0, Bsz * ((C + W - 1) / W), 1, [&](int64_t begin, int64_t end) {
      conv_fwd_rows<scalar_t>(begin, end, x.data_ptr<scalar_t>(), x.stride(0), x.stride(1), w.data_ptr<scalar_t>(),
                              bias.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), L, K, C);
    });
  });
  return out;
}

// gpre_t = g_t silu'(pre_t);  gx_t = sum_j w[K-1-j] gpre_{t+j};  gw[K-1-j] = sum_{b,t} x_{t-j} gpre_t;
// gbias = sum_{b,t} gpre_t. Per batch row partial sums of gw, gbias (summed after: deterministic).
template <typename T>
void conv_bwd_rows(int64_t begin, int64_t end, const T* pg, const T* px, int64_t sb, int64_t sl, const T* pw,
                   const T* pb, T* pgx, T* pgw, T* pgb, int64_t L, int64_t K, int64_t C) {
  const int64_t chunks = (C + W - 1) / W;
  std::vector<Vec<T>> pre(L);
  for (int64_t b = begin; b < end; ++b) {
    for (int64_t c = 0; c < chunks; ++c) {
      const int64_t c0 = c * W, wn = std::min(W, C - c0);
      const T* xb = px + b * sb + c0;
      conv_pre(xb, sl, pw, pb, L, K, C, c0, wn, pre.data());
      Vec<T> gbias{};
      for (int64_t t = 0; t < L; ++t) {
        const Vec<T> s = sigmoid_lanes(pre[t]);
        pre[t] = load(pg + (b * L + t) * C + c0, wn) * s * (1 + pre[t] * (1 - s));  // now gpre_t
        gbias += pre[t];
      }
      store(pgb + b * C + c0, gbias, wn);
      for (int64_t j = 0; j < K; ++j) {
        Vec<T> gwj{};
        for (int64_t t = j; t < L; ++t) gwj += load(xb + (t - j) * sl, wn) * pre[t];
        store(pgw + (b * K + K - 1 - j) * C + c0, gwj, wn);
      }
      for (int64_t t = 0; t < L; ++t) {
        Vec<T> acc{};
        for (int64_t j = 0; j < K && t + j < L; ++j) acc += load(pw + (K - 1 - j) * C + c0, wn) * pre[t + j];
        store(pgx + (b * L + t) * C + c0, acc, wn);
      }
    }
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> conv_silu_bwd(const at::Tensor& g, const at::Tensor& x, const at::Tensor& w,
                                                             const at::Tensor& bias) {
  check_conv(x, w, bias);
  const int64_t Bsz = x.size(0), L = x.size(1), C = x.size(2), K = w.size(0);
  TORCH_CHECK(g.sizes() == x.sizes() && g.is_contiguous() && g.scalar_type() == x.scalar_type(),
              "uloc conv: grad must be contiguous and shaped like x");
  auto gx = at::empty({Bsz, L, C}, x.options());
  auto gw_rows = at::empty({Bsz, K, C}, x.options()), gb_rows = at::empty({Bsz, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "uloc_conv_bwd", [&] {
    at::parallel_for(0, Bsz, 1, [&](int64_t begin, int64_t end) {
      conv_bwd_rows<scalar_t>(begin, end, g.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), x.stride(0), x.stride(1),
                              w.data_ptr<scalar_t>(), bias.data_ptr<scalar_t>(), gx.data_ptr<scalar_t>(),
                              gw_rows.data_ptr<scalar_t>(), gb_rows.data_ptr<scalar_t>(), L, K, C);
    });
  });
  return {gx, gw_rows.sum(0), gb_rows.sum(0)};
}

}  // namespace

TORCH_LIBRARY(uloc_scan, m) {
  m.def("fwd(Tensor u, Tensor delta, Tensor A, Tensor B, Tensor C) -> Tensor");
  m.def("bwd(Tensor gy, Tensor u, Tensor delta, Tensor A, Tensor B, Tensor C) -> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("gated_fwd(Tensor u, Tensor dt, Tensor A, Tensor B, Tensor C, Tensor D, Tensor z, Tensor delta_bias) -> Tensor");
  m.def("gated_bwd(Tensor gy, Tensor u, Tensor dt, Tensor A, Tensor B, Tensor C, Tensor D, Tensor z, Tensor delta_bias) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("conv_silu(Tensor x, Tensor w, Tensor bias) -> Tensor");
  m.def("conv_silu_bwd(Tensor g, Tensor x, Tensor w, Tensor bias) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(uloc_scan, CPU, m) {
  m.impl("fwd", &scan_fwd);
  m.impl("bwd", &scan_bwd);
  m.impl("gated_fwd", &gated_fwd);
  m.impl("gated_bwd", &gated_bwd);
  m.impl("conv_silu", &conv_silu_fwd);
  m.impl("conv_silu_bwd", &conv_silu_bwd);
}
