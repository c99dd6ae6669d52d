// Preprocessing's passes over many points in C++ (pointcloud/preprocess.py):
//
// - masked_prevoxel: the pre-voxel grid of the rows numpy's crop keeps, in one pass over the raw capture (numpy
//   copies the kept rows, converts them to float64, then reduces them with a dozen array operations). The
//   same arithmetic as preprocess._voxel_reduce: each pre-voxel's sum is its points' coordinates added in
//   capture order, as np.bincount adds them, and the voxels come in the grid's key order: the same voxels, bit
//   for bit (tests/test_pointcloud_native.py). The crop itself stays numpy's (its BLAS products round as they
//   do, which a loop here would not reproduce for points on the box's faces).
// - plane_band_moments: one step of the table plane's least-squares refinement (preprocess.refine_plane) on
//   numpy's band, in two passes over the pre-voxels, where numpy copies and reduces them with half a dozen
//   operators; the same plane to rounding;
// - voxel_neighbour_max: the flying-pixel test's 26-neighbour search over a table of the occupied cells;
// - outlier_inliers: open3d's statistical outlier removal on a k-d tree of ours (the same k-NN distances and
//   sums, the same mask; ~30 % faster than open3d's on the pre-voxels).
// - incidence_cosine and depth_points: the simulated camera's per-pixel passes (pointcloud/noise.py
//   incidence_cosine, pointcloud/camera.py depth_to_points) in one pass each, where numpy makes a dozen image-wide
//   temporaries. Each value is computed with the operations numpy performs, in its order and precisions (the
//   depths and their differences in float32, the back-projected x and y and everything after in float64,
//   numpy's promotions): the same images bit for bit (tests/test_pointcloud_native.py).

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <vector>

namespace py = pybind11;

namespace {

constexpr int kClasses = 7;
constexpr int64_t kMaxGridCells = int64_t(1) << 28;  // the pre-voxel occupancy bitmap: at most 32 MB

template <typename T>
using Arr = py::array_t<T, py::array::c_style | py::array::forcecast>;

// Rank structure over an occupancy bitmap: a cell's voxel index is the number of occupied cells before it.
struct Ranks {
  std::vector<uint64_t> bits;
  std::vector<int64_t> before;  // occupied cells in the words before each word
  explicit Ranks(int64_t cells) : bits((cells + 63) / 64, 0), before((cells + 63) / 64 + 1, 0) {}
  void set(int64_t key) { bits[key >> 6] |= uint64_t(1) << (key & 63); }
  int64_t finish() {
    for (size_t w = 0; w < bits.size(); ++w) before[w + 1] = before[w] + __builtin_popcountll(bits[w]);
    return before.back();
  }
  int64_t rank(int64_t key) const {
    uint64_t below = (uint64_t(1) << (key & 63)) - 1;
    return before[key >> 6] + __builtin_popcountll(bits[key >> 6] & below);
  }
};

template <typename T>
py::object masked_prevoxel_t(const Arr<T>& points, const Arr<bool>& keep, double size, const py::object& labels_obj) {
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (N, 3)");
  const int64_t n = points.shape(0);
  if (keep.ndim() != 1 || keep.shape(0) != n) throw std::invalid_argument("keep must be (N,)");
  if (!(size > 0)) throw std::invalid_argument("size must be > 0");
  const T* p = points.data();
  const bool* kp = keep.data();
  const int64_t* labels = nullptr;
  Arr<int64_t> lab_arr;
  if (!labels_obj.is_none()) {
    lab_arr = labels_obj.cast<Arr<int64_t>>();
    if (lab_arr.ndim() != 1 || lab_arr.shape(0) != n) throw std::invalid_argument("labels must be (N,)");
    labels = lab_arr.data();
  }
  // Pass 1: the kept rows' cells (floor(double(x) / size), as _voxel_reduce on the rows converted to float64).
  std::vector<int64_t> kept;
  std::vector<int64_t> cells;
  kept.reserve(n / 2);
  cells.reserve(3 * (n / 2));
  int64_t cmin[3] = {std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::max(),
                     std::numeric_limits<int64_t>::max()};
  int64_t cmax[3] = {std::numeric_limits<int64_t>::min(), std::numeric_limits<int64_t>::min(),
                     std::numeric_limits<int64_t>::min()};
  for (int64_t i = 0; i < n; ++i) {
    if (!kp[i]) continue;
    const T* r = p + 3 * i;
    if (labels && (labels[i] < 0 || labels[i] >= kClasses)) return py::none();  // Python says which
    int64_t cell[3];
    for (int k = 0; k < 3; ++k) {
      const double f = std::floor(double(r[k]) / size);
      if (!(std::fabs(f) < 4e18)) return py::none();  // NaN kept by an open box, or huge: numpy's path
      cell[k] = int64_t(f);
      cmin[k] = std::min(cmin[k], cell[k]);
      cmax[k] = std::max(cmax[k], cell[k]);
    }
    kept.push_back(i);
    cells.insert(cells.end(), cell, cell + 3);
  }
  const int64_t m = int64_t(kept.size());
  int64_t dims[3] = {1, 1, 1};
  if (m) {
    double total = 1.0;
    for (int k = 0; k < 3; ++k) {
      dims[k] = cmax[k] - cmin[k] + 1;
      total *= double(dims[k]);
    }
    if (total > double(kMaxGridCells)) return py::none();  // too sparse for a bitmap: numpy's path sorts
  }
  // Pass 2: occupancy and voxel indices in key order ((x * dy + y) * dz + z, as _voxel_reduce's key).
  Ranks ranks(m ? dims[0] * dims[1] * dims[2] : 1);
  std::vector<int64_t> key(m);
  for (int64_t j = 0; j < m; ++j) {
    const int64_t* c = cells.data() + 3 * j;
    key[j] = ((c[0] - cmin[0]) * dims[1] + (c[1] - cmin[1])) * dims[2] + (c[2] - cmin[2]);
    ranks.set(key[j]);
  }
  const int64_t v = m ? ranks.finish() : 0;
  // Pass 3: sums in capture order (np.bincount's), counts and label counts.
  py::array_t<double> means({v, int64_t(3)});
  py::array_t<int64_t> counts(v);
  double* mean = means.mutable_data();
  int64_t* count = counts.mutable_data();
  std::fill(mean, mean + 3 * v, 0.0);
  std::fill(count, count + v, 0);
  py::object label_counts = py::none();
  int64_t* lc = nullptr;
  if (labels) {
    py::array_t<int64_t> lca({v, int64_t(kClasses)});
    lc = lca.mutable_data();
    std::fill(lc, lc + kClasses * v, 0);
    label_counts = lca;
  }
  for (int64_t j = 0; j < m; ++j) {
    const int64_t u = ranks.rank(key[j]);
    const T* r = p + 3 * kept[j];
    for (int k = 0; k < 3; ++k) mean[3 * u + k] += double(r[k]);
    count[u] += 1;
    if (lc) lc[kClasses * u + labels[kept[j]]] += 1;
  }
  for (int64_t u = 0; u < v; ++u)
    for (int k = 0; k < 3; ++k) mean[3 * u + k] = mean[3 * u + k] / double(count[u]);
  return py::make_tuple(means, counts, label_counts, m);
}

py::object masked_prevoxel(const py::array& points, const Arr<bool>& keep, double size, const py::object& labels) {
  if (py::isinstance<py::array_t<float>>(points))
    return masked_prevoxel_t<float>(points.cast<Arr<float>>(), keep, size, labels);
  return masked_prevoxel_t<double>(points.cast<Arr<double>>(), keep, size, labels);
}

// One least-squares step of preprocess.refine_plane on the points of a band (the mask: numpy's own test of the
// distance, so that no point changes sides): their count, mean (summed row after row, as numpy sums along the
// first axis: the same mean) and scatter matrix sum (p - mean)(p - mean)^T (BLAS's product agrees to rounding).
py::tuple plane_band_moments(const Arr<double>& points, const Arr<bool>& band) {
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (N, 3)");
  const int64_t n = points.shape(0);
  if (band.ndim() != 1 || band.shape(0) != n) throw std::invalid_argument("band must be (N,)");
  const double* p = points.data();
  const bool* in = band.data();
  int64_t count = 0;
  double sum[3] = {0.0, 0.0, 0.0};
  for (int64_t i = 0; i < n; ++i) {
    if (!in[i]) continue;
    count += 1;
    for (int a = 0; a < 3; ++a) sum[a] += p[3 * i + a];
  }
  py::array_t<double> mean(3), scatter({3, 3});
  double* c = mean.mutable_data();
  double* S = scatter.mutable_data();
  for (int a = 0; a < 3; ++a) c[a] = count ? sum[a] / double(count) : 0.0;
  double s[6] = {0, 0, 0, 0, 0, 0};
  for (int64_t i = 0; i < n; ++i) {
    if (!in[i]) continue;
    const double* r = p + 3 * i;
    const double dx = r[0] - c[0], dy = r[1] - c[1], dz = r[2] - c[2];
    s[0] += dx * dx;
    s[1] += dx * dy;
    s[2] += dx * dz;
    s[3] += dy * dy;
    s[4] += dy * dz;
    s[5] += dz * dz;
  }
  const int idx[9] = {0, 1, 2, 1, 3, 4, 2, 4, 5};
  for (int j = 0; j < 9; ++j) S[j] = s[idx[j]];
  return py::make_tuple(count, mean, scatter);
}

// preprocess.sparse_voxel_mask's neighbour search: for each pre-voxel mean, the largest weight among the
// voxels of the 26 cells around its own (0 where none is occupied); a cell's weight is that of its first
// point, as np.unique's first index gives it. The points are sorted (stably) into columns of cells along z,
// on a dense grid of the columns: 9 short column scans per point instead of numpy's 26 gathers from a dense
// grid of the whole bounding box (tens of MB, touched anew at every capture). None where the columns' grid
// would be too large (numpy's path).
py::object voxel_neighbour_max(const Arr<double>& points, const Arr<int64_t>& weights, double size) {
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (N, 3)");
  const int64_t n = points.shape(0);
  if (weights.ndim() != 1 || weights.shape(0) != n) throw std::invalid_argument("weights must be (N,)");
  if (!(size > 0)) throw std::invalid_argument("size must be > 0");
  py::array_t<int64_t> out(n);
  int64_t* best = out.mutable_data();
  if (n == 0) return std::move(out);
  const double* p = points.data();
  const int64_t* w = weights.data();
  std::vector<int64_t> cell(3 * n);
  int64_t lo[2] = {std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::max()};
  int64_t hi[2] = {std::numeric_limits<int64_t>::min(), std::numeric_limits<int64_t>::min()};
  for (int64_t i = 0; i < n; ++i)
    for (int a = 0; a < 3; ++a) {
      const double f = std::floor(p[3 * i + a] / size);
      if (!(std::fabs(f) < 1e15)) return py::none();
      cell[3 * i + a] = int64_t(f);
      if (a < 2) {
        lo[a] = std::min(lo[a], cell[3 * i + a]);
        hi[a] = std::max(hi[a], cell[3 * i + a]);
      }
    }
  const int64_t nx = hi[0] - lo[0] + 3, ny = hi[1] - lo[1] + 3;  // one empty column on each side
  if (double(nx) * double(ny) > double(int64_t(1) << 22)) return py::none();  // (16 MB of column starts)
  auto column = [&](int64_t i) { return (cell[3 * i] - lo[0] + 1) * ny + (cell[3 * i + 1] - lo[1] + 1); };
  std::vector<int32_t> start(nx * ny + 1, 0);
  for (int64_t i = 0; i < n; ++i) start[column(i) + 1] += 1;
  int32_t longest = 0;
  for (int64_t c = 0; c < nx * ny; ++c) longest = std::max(longest, start[c + 1]);
  if (longest > 64) return py::none();  // a deep column (each point scans 9 whole columns): numpy's path
  for (int64_t c = 0; c < nx * ny; ++c) start[c + 1] += start[c];
  std::vector<int64_t> zs(n), ws(n);  // each column's points' z cells and weights, in input order
  {
    std::vector<int32_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < n; ++i) {
      const int32_t at = fill[column(i)]++;
      zs[at] = cell[3 * i + 2];
      ws[at] = w[i];
    }
  }
  for (int64_t i = 0; i < n; ++i) {
    const int64_t col = column(i), z = cell[3 * i + 2];
    int64_t m = 0;
    for (int64_t dx = -1; dx <= 1; ++dx)
      for (int64_t dy = -1; dy <= 1; ++dy) {
        const int64_t c = col + dx * ny + dy;
        bool seen[3] = {false, false, false};  // the first point of each of the cells z - 1, z, z + 1
        for (int32_t s = start[c]; s < start[c + 1]; ++s) {
          const int64_t dz = zs[s] - z;
          if (dz < -1 || dz > 1 || seen[dz + 1]) continue;
          seen[dz + 1] = true;
          if (dx || dy || dz) m = std::max(m, ws[s]);
        }
      }
    best[i] = m;
  }
  return std::move(out);
}

// A k-d tree of 3D points (median splits on the widest side, leaves of at most 8) for exact k-nearest search.
class KdTree {
 public:
  explicit KdTree(const double* p, int64_t n) : p_(p), idx_(n) {
    std::iota(idx_.begin(), idx_.end(), int64_t(0));
    nodes_.reserve(size_t(2 * n / 4 + 8));
    build(0, n);
  }
  // The k smallest squared distances from q to the tree's points (q itself included when it is one), ascending.
  void nearest(const double* q, int64_t k, std::vector<double>& best) const {
    best.clear();
    search(0, q, k, best);
  }

 private:
  struct Node {
    int64_t begin, end, left, right;  // leaf: left < 0
    int dim;
    double split;
  };
  const double* p_;
  std::vector<int64_t> idx_;
  std::vector<Node> nodes_;

  int64_t build(int64_t begin, int64_t end) {
    const int64_t id = int64_t(nodes_.size());
    nodes_.push_back({begin, end, -1, -1, 0, 0.0});
    if (end - begin <= 8) return id;
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t i = begin; i < end; ++i)
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], p_[3 * idx_[i] + a]);
        hi[a] = std::max(hi[a], p_[3 * idx_[i] + a]);
      }
    int dim = 0;
    for (int a = 1; a < 3; ++a)
      if (hi[a] - lo[a] > hi[dim] - lo[dim]) dim = a;
    if (!(hi[dim] > lo[dim])) return id;  // all points equal: one leaf
    const int64_t mid = begin + (end - begin) / 2;
    std::nth_element(idx_.begin() + begin, idx_.begin() + mid, idx_.begin() + end,
                     [&](int64_t a, int64_t b) { return p_[3 * a + dim] < p_[3 * b + dim]; });
    const double split = p_[3 * idx_[mid] + dim];
    const int64_t left = build(begin, mid);
    const int64_t right = build(mid, end);
    nodes_[id].left = left;
    nodes_[id].right = right;
    nodes_[id].dim = dim;
    nodes_[id].split = split;
    return id;
  }

  void search(int64_t id, const double* q, int64_t k, std::vector<double>& best) const {
    const Node& nd = nodes_[id];
    if (nd.left < 0) {
      for (int64_t i = nd.begin; i < nd.end; ++i) {
        const double* o = p_ + 3 * idx_[i];
        const double dx = q[0] - o[0], dy = q[1] - o[1], dz = q[2] - o[2];
        double d = 0.0;
        d = d + dx * dx;
        d = d + dy * dy;
        d = d + dz * dz;
        if (int64_t(best.size()) == k && d >= best.back()) continue;
        best.insert(std::upper_bound(best.begin(), best.end(), d), d);
        if (int64_t(best.size()) > k) best.pop_back();
      }
      return;
    }
    const double off = q[nd.dim] - nd.split;  // left holds coordinates <= split, right >= split
    const int64_t near = off < 0 ? nd.left : nd.right, far = off < 0 ? nd.right : nd.left;
    search(near, q, k, best);
    if (int64_t(best.size()) < k || off * off <= best.back()) search(far, q, k, best);
  }
};

// open3d's PointCloud::RemoveStatisticalOutliers on (M, 3) float64 points, on a k-d tree of ours: each point's
// mean distance to its k nearest (itself included), the square roots summed in ascending order; the cloud's
// mean of those and their standard deviation (M - 1) summed in index order; a point is kept when its mean is
// > 0 and < mean + std_ratio * std. The same distances and sums as open3d's, so the same mask.
py::array_t<bool> outlier_inliers(const Arr<double>& points, int64_t k, double std_ratio) {
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (M, 3)");
  if (k < 1) throw std::invalid_argument("k must be >= 1");
  const int64_t m = points.shape(0);
  const double* p = points.data();
  for (int64_t i = 0; i < 3 * m; ++i)
    if (!std::isfinite(p[i])) throw std::invalid_argument("points must be finite");
  py::array_t<bool> keep(m);
  bool* out = keep.mutable_data();
  if (m == 0) return keep;
  const KdTree tree(p, m);
  const int64_t kk = std::min(k, m);
  std::vector<double> avg(m);
  at::parallel_for(0, m, 256, [&](int64_t begin, int64_t end) {
    std::vector<double> best;
    best.reserve(kk + 1);
    for (int64_t i = begin; i < end; ++i) {
      tree.nearest(p + 3 * i, kk, best);
      double sum = 0.0;
      for (double d : best) sum += std::sqrt(d);
      avg[i] = sum / double(best.size());
    }
  });
  double mean = 0.0;
  for (int64_t i = 0; i < m; ++i) mean = avg[i] > 0 ? mean + avg[i] : mean;
  mean /= double(m);
  double sq = 0.0;
  for (int64_t i = 0; i < m; ++i) sq = sq + (avg[i] > 0 ? (avg[i] - mean) * (avg[i] - mean) : 0.0);
  const double threshold = mean + std_ratio * std::sqrt(sq / double(m - 1));
  for (int64_t i = 0; i < m; ++i) out[i] = avg[i] > 0 && avg[i] < threshold;
  return keep;
}

// noise.py's one_sided for one interior pixel along one axis: the forward difference P[next] - P[here] or the
// backward one P[here] - P[prev], whichever is shorter (the forward one also where the backward length is
// not finite). x, y in float64, z in float32, as numpy computes them.
struct Diff {
  double x, y;
  float z;
};

inline Diff diff_of(double x1, double y1, float z1, double x0, double y0, float z0) {
  return {x1 - x0, y1 - y0, z1 - z0};
}

inline double length2(const Diff& d) {
  double n2 = d.x * d.x;
  n2 += d.y * d.y;
  n2 += double(d.z * d.z);
  return n2;
}

inline Diff shorter(const Diff& f, const Diff& b) {
  const double f2 = length2(f), b2 = length2(b);
  return (f2 < b2 || !std::isfinite(b2)) ? f : b;
}

py::array_t<float> incidence_cosine(const Arr<float>& depth, double fx, double fy, double cx, double cy) {
  if (depth.ndim() != 2) throw std::invalid_argument("depth must be (H, W)");
  const int64_t h = depth.shape(0), w = depth.shape(1);
  py::array_t<float> out({h, w});
  float* c = out.mutable_data();
  std::fill(c, c + h * w, 0.0f);
  if (h < 3 || w < 3) return out;
  const float* z = depth.data();
  std::vector<double> u(w), v(h);
  for (int64_t j = 0; j < w; ++j) u[j] = (double(float(j) + 0.5f) - cx) / fx;
  for (int64_t i = 0; i < h; ++i) v[i] = (double(float(i) + 0.5f) - cy) / fy;
  auto X = [&](int64_t i, int64_t j) { return u[j] * double(z[i * w + j]); };
  auto Y = [&](int64_t i, int64_t j) { return v[i] * double(z[i * w + j]); };
  auto D = [&](int64_t i1, int64_t j1, int64_t i0, int64_t j0) {
    return diff_of(X(i1, j1), Y(i1, j1), z[i1 * w + j1], X(i0, j0), Y(i0, j0), z[i0 * w + j0]);
  };
  at::parallel_for(1, h - 1, 16, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t j = 1; j < w - 1; ++j) {
        const Diff a = shorter(D(i, j + 1, i, j), D(i, j, i, j - 1));
        const Diff b = shorter(D(i + 1, j, i, j), D(i, j, i - 1, j));
        const double az = double(a.z), bz = double(b.z);
        const double nx = a.y * bz - az * b.y;
        const double ny = az * b.x - a.x * bz;
        const double nz = a.x * b.y - a.y * b.x;
        const double ru = u[j], rv = v[i];
        const double dot = std::fabs(nx * ru + ny * rv + nz);
        const double norm = std::sqrt((nx * nx + ny * ny + nz * nz) * (ru * ru + rv * rv + 1.0));
        const float cos = float(dot / norm);
        c[i * w + j] = std::isfinite(cos) ? cos : 0.0f;  // numpy's nan_to_num(nan=0, posinf=0, neginf=0)
      }
    }
  });
  return out;
}

py::tuple depth_points(const Arr<float>& depth, double fx, double fy, double cx, double cy) {
  if (depth.ndim() != 2) throw std::invalid_argument("depth must be (H, W)");
  const int64_t h = depth.shape(0), w = depth.shape(1);
  const float* z = depth.data();
  py::array_t<bool> valid({h, w});
  bool* ok = valid.mutable_data();
  int64_t n = 0;
  for (int64_t k = 0; k < h * w; ++k) n += (ok[k] = std::isfinite(z[k]) && z[k] > 0.0f);
  py::array_t<float> pts({n, int64_t(3)});
  float* p = pts.mutable_data();
  for (int64_t i = 0, r = 0; i < h; ++i)
    for (int64_t j = 0; j < w; ++j) {
      if (!ok[i * w + j]) continue;
      const double zz = double(z[i * w + j]);
      p[3 * r] = float((double(j) + 0.5 - cx) / fx * zz);
      p[3 * r + 1] = float((double(i) + 0.5 - cy) / fy * zz);
      p[3 * r + 2] = z[i * w + j];
      ++r;
    }
  return py::make_tuple(pts, valid);
}

}  // namespace

void bind_cloud_kernels(py::module_& m) {
  m.def("masked_prevoxel", &masked_prevoxel, "preprocess's pre-voxel grid of the cropped rows in one pass (or None)");
  m.def("outlier_inliers", &outlier_inliers, "open3d's statistical outlier removal (the same mask)");
  m.def("voxel_neighbour_max", &voxel_neighbour_max, "preprocess.sparse_voxel_mask's neighbour search");
  m.def("plane_band_moments", &plane_band_moments, "one least-squares step of preprocess.refine_plane");
  m.def("incidence_cosine", &incidence_cosine, "noise.incidence_cosine of a float32 depth image (the same image)");
  m.def("depth_points", &depth_points, "camera.depth_to_points of a float32 depth image (the same points and mask)");
}
