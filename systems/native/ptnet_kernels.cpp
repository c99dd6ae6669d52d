// Fused CPU kernels for ptnet inference (no autograd); see __init__.py for when they are used.
//
// Each kernel computes what a sequence of torch operators of ptnet.py / ops.py computes, per point, without
// materializing the (N, K, C) neighbourhood tensors: on the 2-core machine those tensors, written and read
// again by every operator, are what the forward pass spends its time on (memory traffic, not arithmetic).
// Rows are split over torch's intra-op threads (at::parallel_for), so torch.set_num_threads applies.
//
// Float order: the kNN distances are summed exactly as ops._nearest_in_windows sums them (x, then y, then z,
// no fused multiply-add: built with -ffp-contract=off), so the neighbours chosen are the same; the attention
// uses explicit std::fma and other summation orders, so it differs from the torch operators by rounding.

#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

namespace {

void check_cpu_float(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.scalar_type() == torch::kFloat32, name, " must be float32");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions, got ", t.dim());
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

void check_cpu_long(const torch::Tensor& t, const char* name, int64_t dim) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be on the CPU");
  TORCH_CHECK(t.scalar_type() == torch::kInt64, name, " must be int64");
  TORCH_CHECK(t.dim() == dim, name, " must have ", dim, " dimensions, got ", t.dim());
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

}  // namespace

// ops.serial_knn's candidate search for one cloud: each query's candidates are ``width`` consecutive points
// of each curve's sorted order, from start0[i] on the first curve and start1[i] on the second; a second-curve
// candidate whose place on the first curve lies in the query's first window is a duplicate and skipped.
// Returns (idx (M, k) int64 point indices, dist2 (M, k)), nearest first, ties to the earlier candidate
// (first curve before second, then by place).
//   query (M, 3); sorted0, sorted1 (3, N): the reference points' x, y and z rows in each curve's order (rows,
//   so that a window's distances are contiguous loads); order0, order1 (N):
//   point index at each place; cross (N): the first curve's place of each place of the second curve's order.
std::vector<torch::Tensor> serial_window_knn(torch::Tensor query, torch::Tensor sorted0, torch::Tensor sorted1,
                                             torch::Tensor order0, torch::Tensor order1, torch::Tensor cross,
                                             torch::Tensor start0, torch::Tensor start1, int64_t width,
                                             int64_t k) {
  check_cpu_float(query, "query", 2);
  check_cpu_float(sorted0, "sorted0", 2);
  check_cpu_float(sorted1, "sorted1", 2);
  check_cpu_long(order0, "order0", 1);
  check_cpu_long(order1, "order1", 1);
  check_cpu_long(cross, "cross", 1);
  check_cpu_long(start0, "start0", 1);
  check_cpu_long(start1, "start1", 1);
  const int64_t M = query.size(0), N = sorted0.size(1);
  TORCH_CHECK(sorted0.size(0) == 3 && sorted1.size(0) == 3 && sorted1.size(1) == N, "sorted points must be (3, N)");
  TORCH_CHECK(width >= 1 && width <= N, "width must be in [1, N]");
  TORCH_CHECK(k >= 1 && k <= width, "k must be in [1, width]");
  TORCH_CHECK(start0.size(0) == M && start1.size(0) == M, "one start per query");
  auto idx = torch::empty({M, k}, order0.options());
  auto dist = torch::empty({M, k}, query.options());
  const float* q = query.data_ptr<float>();
  const float* s0 = sorted0.data_ptr<float>();
  const float* s1 = sorted1.data_ptr<float>();
  const int64_t* o0 = order0.data_ptr<int64_t>();
  const int64_t* o1 = order1.data_ptr<int64_t>();
  const int64_t* cr = cross.data_ptr<int64_t>();
  const int64_t* st0 = start0.data_ptr<int64_t>();
  const int64_t* st1 = start1.data_ptr<int64_t>();
  int64_t* out_i = idx.data_ptr<int64_t>();
  float* out_d = dist.data_ptr<float>();
  const float inf = std::numeric_limits<float>::infinity();
  // The visiting order: each window's middle first, then alternately one place further down and up.
  std::vector<int64_t> visit;
  visit.reserve(2 * width);
  for (int64_t c = 0; c < 2; ++c)
    for (int64_t s = 0; s < width; ++s) {
      const int64_t half = (s + 1) / 2, o = width / 2 + (s % 2 == 1 ? -half : half);
      visit.push_back(c * width + o);
    }
  at::parallel_for(0, M, 64, [&](int64_t begin, int64_t end) {
    std::vector<float> d(2 * width);
    std::vector<int64_t> pick(k);
    std::vector<float> best_d(k);
    for (int64_t i = begin; i < end; ++i) {
      const float qx = q[3 * i], qy = q[3 * i + 1], qz = q[3 * i + 2];
      const int64_t a0 = st0[i], a1 = st1[i];
      for (int64_t c = 0; c < 2; ++c) {
        const float* base = (c == 0 ? s0 : s1) + (c == 0 ? a0 : a1);
        const float* __restrict xs = base;
        const float* __restrict ys = base + N;
        const float* __restrict zs = base + 2 * N;
        float* __restrict dc = d.data() + c * width;
        for (int64_t o = 0; o < width; ++o) {
          const float dx = xs[o] - qx;
          float v = dx * dx;
          const float dy = ys[o] - qy;
          v = v + dy * dy;
          const float dz = zs[o] - qz;
          dc[o] = v + dz * dz;
        }
      }
      for (int64_t o = 0; o < width; ++o) {
        const int64_t r = cr[a1 + o] - a0;
        if (r >= 0 && r < width) d[width + o] = inf;
      }
      // The k smallest by (distance, candidate) -- of equal distances the earlier candidate first, as a
      // first-minimum search would choose -- by insertion into a sorted list. The candidates are visited from
      // the middle of each window outwards (where the curve puts the query's nearest), so the list is tight
      // early and most of the others are turned away by one comparison; the order of the visits does not
      // change the result, the key is total.
      int64_t filled = 0;
      for (int64_t t = 0; t < 2 * width; ++t) {
        const int64_t j = visit[t];
        const float v = d[j];
        if (filled == k && !(v < best_d[k - 1] || (v == best_d[k - 1] && j < pick[k - 1]))) continue;
        int64_t pos = filled < k ? filled++ : k - 1;
        while (pos > 0 && (best_d[pos - 1] > v || (best_d[pos - 1] == v && pick[pos - 1] > j))) {
          best_d[pos] = best_d[pos - 1];
          pick[pos] = pick[pos - 1];
          --pos;
        }
        best_d[pos] = v;
        pick[pos] = j;
      }
      for (int64_t t = 0; t < k; ++t) {
        const int64_t j = pick[t];
        out_d[i * k + t] = best_d[t];
        out_i[i * k + t] = j < width ? o0[a0 + j] : o1[a1 + j - width];
      }
    }
  });
  return {idx, dist};
}

// max over each row's neighbours: out[i, c] = max_j y[nbr[i, j], c]; y (N, C), nbr (M, K) -> (M, C).
torch::Tensor gather_max(torch::Tensor y, torch::Tensor nbr) {
  check_cpu_float(y, "y", 2);
  check_cpu_long(nbr, "nbr", 2);
  const int64_t N = y.size(0), C = y.size(1), M = nbr.size(0), K = nbr.size(1);
  TORCH_CHECK(K >= 1, "at least one neighbour per row");
  auto out = torch::empty({M, C}, y.options());
  const float* yp = y.data_ptr<float>();
  const int64_t* np_ = nbr.data_ptr<int64_t>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, M, 16, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      float* o = op + i * C;
      const int64_t* row = np_ + i * K;
      TORCH_CHECK(row[0] >= 0 && row[0] < N, "neighbour index out of range");
      std::copy(yp + row[0] * C, yp + row[0] * C + C, o);
      for (int64_t j = 1; j < K; ++j) {
        TORCH_CHECK(row[j] >= 0 && row[j] < N, "neighbour index out of range");
        const float* r = yp + row[j] * C;
        for (int64_t c = 0; c < C; ++c) o[c] = std::max(o[c], r[c]);
      }
    }
  });
  return out;
}

// ptnet._VectorAttention for one cloud, per point i and its K neighbours j (nbr (N, K)), G groups of C / G:
//   h_ij = relu(P_j - P_i + b1)                     (P = W1 pos / scale, (N, C))
//   a_ij = M h_ij + cst + Aq_i - Ak_j               (M = A W2 as Mt (C, G); Aq, Ak (N, G))
//   w_ij = softmax_j(A2 relu(a_ij) + bA2)           (A2 (G, G))
//   out_i[g, :] = sum_j w_ijg v_j[g, :] + W2_g (sum_j w_ijg h_ij) + b2_g   (W2 as W2t (G, C, C / G))
// GG > 0: the group count known at compile time (the loops over groups unroll into registers); 0: any.
template <int GG>
void attention_rows(int64_t begin, int64_t end, int64_t N, int64_t C, int64_t K, int64_t G_rt,
                    const float* __restrict pp, const float* __restrict vp, const float* __restrict aqp,
                    const float* __restrict akp, const int64_t* __restrict np_, const float* __restrict b1p,
                    const float* __restrict mtp, const float* __restrict cstp, const float* __restrict a2p,
                    const float* __restrict ba2p, const float* __restrict w2p, const float* __restrict b2p,
                    float* __restrict op) {
  const int64_t G = GG > 0 ? GG : G_rt;
  const int64_t Cg = C / G;
  std::vector<float> hbuf(K * C), abuf(G), wbuf(K * G), hwbuf(G * C);
  float* __restrict h = hbuf.data();
  float* __restrict a = abuf.data();
  float* __restrict w = wbuf.data();
  float* __restrict hw = hwbuf.data();
  for (int64_t i = begin; i < end; ++i) {
    const int64_t* row = np_ + i * K;
    const float* __restrict Pi = pp + i * C;
    for (int64_t j = 0; j < K; ++j) {
      const int64_t n = row[j];
      TORCH_CHECK(n >= 0 && n < N, "neighbour index out of range");
      const float* __restrict Pj = pp + n * C;
      float* __restrict hj = h + j * C;
      for (int64_t c = 0; c < C; ++c) hj[c] = std::max(Pj[c] - Pi[c] + b1p[c], 0.0f);
      for (int64_t g = 0; g < G; ++g) a[g] = cstp[g] + aqp[i * G + g] - akp[n * G + g];
      for (int64_t c = 0; c < C; ++c) {
        const float hc = hj[c];
        const float* __restrict mc = mtp + c * G;
        for (int64_t g = 0; g < G; ++g) a[g] = std::fma(hc, mc[g], a[g]);
      }
      float* __restrict wj = w + j * G;
      for (int64_t g = 0; g < G; ++g) wj[g] = ba2p[g];
      for (int64_t e = 0; e < G; ++e) {
        const float r = std::max(a[e], 0.0f);
        for (int64_t g = 0; g < G; ++g) wj[g] = std::fma(a2p[e * G + g], r, wj[g]);
      }
    }
    for (int64_t g = 0; g < G; ++g) {  // softmax over the neighbours, per group
      float mx = w[g];
      for (int64_t j = 1; j < K; ++j) mx = std::max(mx, w[j * G + g]);
      float sum = 0.0f;
      for (int64_t j = 0; j < K; ++j) {
        const float e = std::exp(w[j * G + g] - mx);
        w[j * G + g] = e;
        sum += e;
      }
      const float inv = 1.0f / sum;
      for (int64_t j = 0; j < K; ++j) w[j * G + g] *= inv;
    }
    float* __restrict o = op + i * C;
    for (int64_t c = 0; c < C; ++c) o[c] = b2p[c];
    for (int64_t c = 0; c < G * C; ++c) hw[c] = 0.0f;
    for (int64_t j = 0; j < K; ++j) {
      const float* __restrict vj = vp + row[j] * C;
      const float* __restrict hj = h + j * C;
      const float* __restrict wj = w + j * G;
      for (int64_t g = 0; g < G; ++g) {
        const float wg = wj[g];
        float* __restrict og = o + g * Cg;
        const float* __restrict vg = vj + g * Cg;
        for (int64_t c = 0; c < Cg; ++c) og[c] = std::fma(wg, vg[c], og[c]);
        float* __restrict hwg = hw + g * C;
        for (int64_t c = 0; c < C; ++c) hwg[c] = std::fma(wg, hj[c], hwg[c]);
      }
    }
    for (int64_t g = 0; g < G; ++g) {
      float* __restrict og = o + g * Cg;
      const float* __restrict hwg = hw + g * C;
      const float* __restrict wt = w2p + g * C * Cg;
      for (int64_t c = 0; c < C; ++c) {
        const float x = hwg[c];
        const float* __restrict wr = wt + c * Cg;
        for (int64_t d = 0; d < Cg; ++d) og[d] = std::fma(x, wr[d], og[d]);
      }
    }
  }
}

// The same for 8 groups of a multiple of 8 channels each (every ptnet level with attention), on 8-float
// vectors (GCC/Clang vector extensions: AVX registers with -march=native): the sums over the neighbours stay
// in registers, and independent accumulators hide the latency of the multiply-adds.
typedef float v8 __attribute__((vector_size(32)));

static inline v8 load8(const float* p) {
  v8 r;
  std::memcpy(&r, p, sizeof(r));
  return r;
}

static inline void store8(float* p, v8 x) { std::memcpy(p, &x, sizeof(x)); }

static inline v8 relu8(v8 x) {
  const v8 zero = {0, 0, 0, 0, 0, 0, 0, 0};
  return x > zero ? x : zero;
}

void attention_rows_g8(int64_t begin, int64_t end, int64_t N, int64_t C, int64_t K,
                       const float* __restrict pp, const float* __restrict vp, const float* __restrict aqp,
                       const float* __restrict akp, const int64_t* __restrict np_, const float* __restrict b1p,
                       const float* __restrict mtp, const float* __restrict cstp, const float* __restrict a2p,
                       const float* __restrict ba2p, const float* __restrict w2p, const float* __restrict b2p,
                       float* __restrict op) {
  constexpr int64_t G = 8;
  const int64_t Cg = C / G;
  std::vector<float> hbuf(K * C), wbuf(K * G), hwbuf(G * C);
  float* __restrict h = hbuf.data();
  float* __restrict w = wbuf.data();
  float* __restrict hw = hwbuf.data();
  const v8 cst = load8(cstp), ba2 = load8(ba2p);
  for (int64_t i = begin; i < end; ++i) {
    const int64_t* row = np_ + i * K;
    const float* __restrict Pi = pp + i * C;
    const v8 base = cst + load8(aqp + i * G);
    for (int64_t j = 0; j < K; ++j) {
      const int64_t n = row[j];
      TORCH_CHECK(n >= 0 && n < N, "neighbour index out of range");
      const float* __restrict Pj = pp + n * C;
      float* __restrict hj = h + j * C;
      for (int64_t c = 0; c < C; c += 8) store8(hj + c, relu8(load8(Pj + c) - load8(Pi + c) + load8(b1p + c)));
    }
    // a_j = base - Ak_j + Mt^T h_j, four neighbours at a time (independent accumulators).
    for (int64_t j0 = 0; j0 < K; j0 += 4) {
      const int64_t nj = std::min<int64_t>(4, K - j0);
      v8 acc[4];
      for (int64_t t = 0; t < nj; ++t) acc[t] = base - load8(akp + row[j0 + t] * G);
      for (int64_t c = 0; c < C; ++c) {
        const v8 m = load8(mtp + c * G);
        for (int64_t t = 0; t < nj; ++t) acc[t] += h[(j0 + t) * C + c] * m;
      }
      for (int64_t t = 0; t < nj; ++t) {
        v8 r = relu8(acc[t]), x = ba2;
        for (int64_t e = 0; e < G; ++e) x += r[e] * load8(a2p + e * G);
        store8(w + (j0 + t) * G, x);
      }
    }
    {  // softmax over the neighbours, per group
      v8 mx = load8(w);
      for (int64_t j = 1; j < K; ++j) {
        const v8 x = load8(w + j * G);
        mx = x > mx ? x : mx;
      }
      v8 sum = {0, 0, 0, 0, 0, 0, 0, 0};
      for (int64_t j = 0; j < K; ++j) {
        v8 x = load8(w + j * G) - mx;
        for (int64_t g = 0; g < G; ++g) x[g] = std::exp(x[g]);
        store8(w + j * G, x);
        sum += x;
      }
      const v8 one = {1, 1, 1, 1, 1, 1, 1, 1};
      const v8 inv = one / sum;
      for (int64_t j = 0; j < K; ++j) store8(w + j * G, load8(w + j * G) * inv);
    }
    float* __restrict o = op + i * C;
    // out_v: each group's own channels of the neighbours' values, weighted.
    for (int64_t g = 0; g < G; ++g) {
      for (int64_t c = 0; c < Cg; c += 8) {
        v8 acc = load8(b2p + g * Cg + c);
        for (int64_t j = 0; j < K; ++j) acc += w[j * G + g] * load8(vp + row[j] * C + g * Cg + c);
        store8(o + g * Cg + c, acc);
      }
    }
    // hw[g, c] = sum_j w_jg h_j[c]: 8 group accumulators per block of 8 channels.
    for (int64_t c = 0; c < C; c += 8) {
      v8 acc[G];
      for (int64_t g = 0; g < G; ++g) acc[g] = v8{0, 0, 0, 0, 0, 0, 0, 0};
      for (int64_t j = 0; j < K; ++j) {
        const v8 hc = load8(h + j * C + c);
        const float* wj = w + j * G;
        for (int64_t g = 0; g < G; ++g) acc[g] += wj[g] * hc;
      }
      for (int64_t g = 0; g < G; ++g) store8(hw + g * C + c, acc[g]);
    }
    // out_d[g] = W2_g hw[g]: Cg / 8 output vectors per group, the sum over c split in two.
    for (int64_t g = 0; g < G; ++g) {
      const float* __restrict hwg = hw + g * C;
      const float* __restrict wt = w2p + g * C * Cg;
      for (int64_t d = 0; d < Cg; d += 8) {
        v8 s0 = {0, 0, 0, 0, 0, 0, 0, 0}, s1 = s0;
        for (int64_t c = 0; c + 1 < C; c += 2) {
          s0 += hwg[c] * load8(wt + c * Cg + d);
          s1 += hwg[c + 1] * load8(wt + (c + 1) * Cg + d);
        }
        store8(o + g * Cg + d, load8(o + g * Cg + d) + s0 + s1);
      }
    }
  }
}

torch::Tensor vector_attention(torch::Tensor P, torch::Tensor v, torch::Tensor Aq, torch::Tensor Ak,
                               torch::Tensor nbr, torch::Tensor b1, torch::Tensor Mt, torch::Tensor cst,
                               torch::Tensor A2t, torch::Tensor bA2, torch::Tensor W2t, torch::Tensor b2) {
  check_cpu_float(P, "P", 2);
  check_cpu_float(v, "v", 2);
  check_cpu_float(Aq, "Aq", 2);
  check_cpu_float(Ak, "Ak", 2);
  check_cpu_long(nbr, "nbr", 2);
  check_cpu_float(b1, "b1", 1);
  check_cpu_float(Mt, "Mt", 2);
  check_cpu_float(cst, "cst", 1);
  check_cpu_float(A2t, "A2t", 2);
  check_cpu_float(bA2, "bA2", 1);
  check_cpu_float(W2t, "W2t", 3);
  check_cpu_float(b2, "b2", 1);
  const int64_t N = P.size(0), C = P.size(1), K = nbr.size(1), G = Aq.size(1);
  TORCH_CHECK(G >= 1 && C % G == 0, "channels must split into the groups");
  TORCH_CHECK(nbr.size(0) == N && v.size(0) == N && v.size(1) == C && Ak.size(0) == N && Aq.size(0) == N,
              "shapes of the attention's inputs disagree");
  TORCH_CHECK(Mt.size(0) == C && Mt.size(1) == G && W2t.size(0) == G && W2t.size(1) == C &&
                  W2t.size(2) == C / G && A2t.size(0) == G && A2t.size(1) == G && b1.size(0) == C &&
                  b2.size(0) == C && cst.size(0) == G && bA2.size(0) == G,
              "shapes of the attention's weights disagree");
  auto out = torch::empty({N, C}, P.options());
  const float *pp = P.data_ptr<float>(), *vp = v.data_ptr<float>(), *aqp = Aq.data_ptr<float>(),
              *akp = Ak.data_ptr<float>(), *b1p = b1.data_ptr<float>(), *mtp = Mt.data_ptr<float>(),
              *cstp = cst.data_ptr<float>(), *a2p = A2t.data_ptr<float>(), *ba2p = bA2.data_ptr<float>(),
              *w2p = W2t.data_ptr<float>(), *b2p = b2.data_ptr<float>();
  const int64_t* np_ = nbr.data_ptr<int64_t>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, N, 8, [&](int64_t begin, int64_t end) {
    if (G == 8 && C % 64 == 0)
      attention_rows_g8(begin, end, N, C, K, pp, vp, aqp, akp, np_, b1p, mtp, cstp, a2p, ba2p, w2p, b2p, op);
    else
      attention_rows<0>(begin, end, N, C, K, G, pp, vp, aqp, akp, np_, b1p, mtp, cstp, a2p, ba2p, w2p, b2p, op);
  });
  return out;
}

// relu(residual + LayerNorm(y)) (or relu(LayerNorm(y)) without a residual) in one pass over the rows, written
// into y (a temporary of the caller's): y (R, C), weight and bias (C), residual (R, C) or an empty tensor.
// Per row: the mean, then the (biased, as torch's) variance about it, each summed in 8 float lanes (the loops
// vectorize; C is a multiple of 8 in ptnet, other widths take one lane), then
// (y - mean) / sqrt(var + eps) * weight + bias; equal to torch's operators to rounding.
namespace {

inline float relu(float v) { return v < 0.0f ? 0.0f : v; }  // NaN stays NaN, as torch.relu

inline float lane_sum(const float* x, int64_t n) {
  if (n % 8 != 0) {
    float s = 0.0f;
    for (int64_t c = 0; c < n; ++c) s += x[c];
    return s;
  }
  float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (int64_t c = 0; c < n; c += 8)
    for (int l = 0; l < 8; ++l) acc[l] += x[c + l];
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

inline float lane_sq(const float* x, int64_t n, float mean) {
  if (n % 8 != 0) {
    float s = 0.0f;
    for (int64_t c = 0; c < n; ++c) s += (x[c] - mean) * (x[c] - mean);
    return s;
  }
  float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (int64_t c = 0; c < n; c += 8)
    for (int l = 0; l < 8; ++l) {
      const float d = x[c + l] - mean;
      acc[l] += d * d;
    }
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

}  // namespace

torch::Tensor layer_norm_relu_(torch::Tensor y, torch::Tensor weight, torch::Tensor bias, torch::Tensor residual,
                               double eps) {
  check_cpu_float(y, "y", 2);
  check_cpu_float(weight, "weight", 1);
  check_cpu_float(bias, "bias", 1);
  const int64_t R = y.size(0), C = y.size(1);
  TORCH_CHECK(C >= 1 && weight.size(0) == C && bias.size(0) == C, "weight and bias must have the rows' width");
  const bool res = residual.numel() > 0;
  if (res) {
    check_cpu_float(residual, "residual", 2);
    TORCH_CHECK(residual.size(0) == R && residual.size(1) == C, "residual must have y's shape");
  }
  float* yp = y.data_ptr<float>();
  const float *wp = weight.data_ptr<float>(), *bp = bias.data_ptr<float>();
  const float* rp = res ? residual.data_ptr<float>() : nullptr;
  const float epsf = float(eps);
  at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      float* __restrict row = yp + i * C;
      const float m = lane_sum(row, C) / float(C);
      const float inv = 1.0f / std::sqrt(lane_sq(row, C, m) / float(C) + epsf);
      if (res) {
        const float* __restrict r = rp + i * C;
        for (int64_t c = 0; c < C; ++c) row[c] = relu(r[c] + ((row[c] - m) * inv * wp[c] + bp[c]));
      } else {
        for (int64_t c = 0; c < C; ++c) row[c] = relu((row[c] - m) * inv * wp[c] + bp[c]);
      }
    }
  });
  return y;
}

void bind_ptnet_kernels(pybind11::module_& m) {
  m.def("serial_window_knn", &serial_window_knn, "serial kNN candidate search (ops.serial_knn)");
  m.def("gather_max", &gather_max, "max over neighbour rows");
  m.def("vector_attention", &vector_attention, "ptnet's grouped vector attention for one cloud");
  m.def("layer_norm_relu_", &layer_norm_relu_, "relu(residual + LayerNorm(y)) into y");
}
