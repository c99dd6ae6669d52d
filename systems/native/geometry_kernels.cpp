// The graph steps of systems/geometry.py on the small point sets of one vessel, in C++ (no scipy.sparse):
//
// - curve_path: order_along_curve's path, the diameter of the Euclidean minimum spanning tree of the points'
//   k-nearest-neighbour graph (of all pairs where that graph is not connected): the same k-NN distances as
//   cKDTree's (squared distance ((0 + dx^2) + dy^2) + dz^2, then its root), the same tree (Kruskal over the
//   edges by weight; a tree is unique where the weights differ), the same tree distances (each node's parent's
//   plus its edge, as Dijkstra adds them) and the same ends (the first farthest node, as np.argmax); where
//   a tie could let scipy choose otherwise (coincident points, equal distances at the k-th neighbour, equal
//   edge weights), None, and the caller takes scipy's;
// - gap_labels: gap_components' connected components of the points closer than a gap (squared distance <= gap^2,
//   as cKDTree.query_pairs), labelled in the order of each component's first point, as scipy's
//   connected_components labels them;
// - project_polyline: project_onto_polyline's exact closest points on the segments, in one loop.
// scipy spends ~1.4 ms of set-up per order_along_curve call on a 100-point set; these take ~0.1 ms.

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <unordered_map>
#include <vector>

namespace py = pybind11;

namespace {

using Arr = py::array_t<double, py::array::c_style | py::array::forcecast>;

inline double sq_dist(const double* a, const double* b) {
  const double dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
  double d = 0.0;
  d = d + dx * dx;
  d = d + dy * dy;
  d = d + dz * dz;
  return d;
}

struct Sets {  // union-find
  std::vector<int64_t> parent;
  explicit Sets(int64_t n) : parent(n) { std::iota(parent.begin(), parent.end(), 0); }
  int64_t find(int64_t i) {
    while (parent[i] != i) i = parent[i] = parent[parent[i]];
    return i;
  }
  bool join(int64_t a, int64_t b) {
    a = find(a);
    b = find(b);
    if (a == b) return false;
    parent[std::max(a, b)] = std::min(a, b);
    return true;
  }
};

const double* points_of(const Arr& points, int64_t& n) {
  if (points.ndim() != 2 || points.shape(1) != 3) throw std::invalid_argument("points must be (N, 3)");
  n = points.shape(0);
  const double* p = points.data();
  for (int64_t i = 0; i < 3 * n; ++i)
    if (!std::isfinite(p[i])) throw std::invalid_argument("points must be finite");
  return p;
}

struct Edge {
  double w;
  int64_t i, j;
};

// Tree distances from `root` (each node's parent's distance plus its edge) and each node's parent (-1: root).
void tree_distances(const std::vector<std::vector<std::pair<int64_t, double>>>& adj, int64_t root,
                    std::vector<double>& dist, std::vector<int64_t>& pred) {
  const int64_t n = int64_t(adj.size());
  dist.assign(n, std::numeric_limits<double>::infinity());
  pred.assign(n, -1);
  std::vector<int64_t> stack{root};
  dist[root] = 0.0;
  while (!stack.empty()) {
    const int64_t u = stack.back();
    stack.pop_back();
    for (const auto& [v, w] : adj[u])
      if (v != pred[u] && std::isinf(dist[v])) {
        dist[v] = dist[u] + w;
        pred[v] = u;
        stack.push_back(v);
      }
  }
}

int64_t first_max(const std::vector<double>& d) {
  return int64_t(std::max_element(d.begin(), d.end()) - d.begin());  // the first of equal maxima
}

// (P,) indices of the path from one end a to the other b (a: the farthest node from node 0; b: from a), or None
// where a tie could make scipy's choice differ from ours (coincident points, equal distances at the k-th
// neighbour, equal edge weights in the tree's order): the caller takes scipy's path there.
py::object curve_path(const Arr& points, int64_t k) {
  int64_t n;
  const double* p = points_of(points, n);
  if (n < 2) throw std::invalid_argument("curve_path needs >= 2 points");
  k = std::min(k, n - 1);
  if (k < 1) throw std::invalid_argument("k must be >= 1");
  // k nearest other points of each (the first k + 1 by distance, the point itself dropped as cKDTree's first).
  std::vector<Edge> edges;
  edges.reserve(n * k);
  std::vector<std::pair<double, int64_t>> cand(n);
  for (int64_t i = 0; i < n; ++i) {
    for (int64_t j = 0; j < n; ++j) cand[j] = {sq_dist(p + 3 * i, p + 3 * j), j};
    auto self_first = [i](const std::pair<double, int64_t>& a, const std::pair<double, int64_t>& b) {
      if (a.first != b.first) return a.first < b.first;
      if ((a.second == i) != (b.second == i)) return a.second == i;
      return a.second < b.second;
    };
    std::partial_sort(cand.begin(), cand.begin() + std::min(k + 2, n), cand.end(), self_first);
    if (cand[0].second != i || cand[1].first == 0.0) return py::none();  // a coincident point
    if (k + 1 < n && cand[k].first == cand[k + 1].first) return py::none();  // a tie at the k-th neighbour
    for (int64_t r = 1; r <= k; ++r) edges.push_back({std::sqrt(cand[r].first) + 1e-12, i, cand[r].second});
  }
  Sets graph(n);
  int64_t parts = n;
  for (const Edge& e : edges) parts -= graph.join(e.i, e.j);
  if (parts != 1) {  // not connected: every pair (as a dense matrix of distances + 1e-12)
    edges.clear();
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = i + 1; j < n; ++j) edges.push_back({std::sqrt(sq_dist(p + 3 * i, p + 3 * j)) + 1e-12, i, j});
  }
  std::stable_sort(edges.begin(), edges.end(), [](const Edge& a, const Edge& b) { return a.w < b.w; });
  for (size_t e = 1; e < edges.size(); ++e) {  // equal weights of two different edges: the order is scipy's
    const Edge &x = edges[e - 1], &y = edges[e];
    const bool same = (x.i == y.i && x.j == y.j) || (x.i == y.j && x.j == y.i);
    if (x.w == y.w && !same) return py::none();
  }
  Sets tree(n);
  std::vector<std::vector<std::pair<int64_t, double>>> adj(n);
  for (const Edge& e : edges)
    if (e.i != e.j && tree.join(e.i, e.j)) {
      adj[e.i].push_back({e.j, e.w});
      adj[e.j].push_back({e.i, e.w});
    }
  std::vector<double> dist;
  std::vector<int64_t> pred;
  tree_distances(adj, 0, dist, pred);
  const int64_t a = first_max(dist);
  tree_distances(adj, a, dist, pred);
  const int64_t b = first_max(dist);
  std::vector<int64_t> path{b};
  while (path.back() != a) {
    if (pred[path.back()] < 0) throw std::runtime_error("minimum spanning tree is not connected");
    path.push_back(pred[path.back()]);
  }
  std::reverse(path.begin(), path.end());
  py::array_t<int64_t> out(int64_t(path.size()));
  std::copy(path.begin(), path.end(), out.mutable_data());
  return std::move(out);
}

// (count, (N,) labels) of the components of the points linked closer than gap (cells of the gap's size).
py::tuple gap_labels(const Arr& points, double gap) {
  int64_t n;
  const double* p = points_of(points, n);
  if (!(gap > 0)) throw std::invalid_argument("gap must be > 0");
  const double r2 = gap * gap;
  struct Key {
    int64_t x, y, z;
    bool operator==(const Key& o) const { return x == o.x && y == o.y && z == o.z; }
  };
  struct Hash {
    size_t operator()(const Key& c) const {
      return size_t(uint64_t(c.x) * 0x9E3779B97F4A7C15ull ^ uint64_t(c.y) * 0xC2B2AE3D27D4EB4Full ^
                    uint64_t(c.z) * 0x165667B19E3779F9ull);
    }
  };
  std::unordered_map<Key, std::vector<int64_t>, Hash> cells;
  cells.reserve(n);
  std::vector<Key> key(n);
  for (int64_t i = 0; i < n; ++i) {
    key[i] = {int64_t(std::floor(p[3 * i] / gap)), int64_t(std::floor(p[3 * i + 1] / gap)),
              int64_t(std::floor(p[3 * i + 2] / gap))};
    cells[key[i]].push_back(i);
  }
  Sets sets(n);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t dx = -1; dx <= 1; ++dx)
      for (int64_t dy = -1; dy <= 1; ++dy)
        for (int64_t dz = -1; dz <= 1; ++dz) {
          auto it = cells.find({key[i].x + dx, key[i].y + dy, key[i].z + dz});
          if (it == cells.end()) continue;
          for (int64_t j : it->second)
            if (j > i && sq_dist(p + 3 * i, p + 3 * j) <= r2) sets.join(i, j);
        }
  py::array_t<int32_t> labels(n);
  int32_t* lab = labels.mutable_data();
  std::vector<int32_t> of_root(n, -1);
  int32_t count = 0;
  for (int64_t i = 0; i < n; ++i) {
    const int64_t r = sets.find(i);
    if (of_root[r] < 0) of_root[r] = count++;
    lab[i] = of_root[r];
  }
  return py::make_tuple(count, labels);
}

// project_onto_polyline's exact closest points: for each point the segment of least squared distance (the
// first of equal ones, as np.argmin), the arc length there (s_vertices[j] + t |ab_j|) and the distance. The
// same arithmetic as numpy's, summed in order (numpy's einsum may round the 3-term dot products differently:
// agreement to rounding). None where a point is as near (to 1e-9 of the distance squared) to two places of
// the line more than 1e-9 m apart in arc length: rounding could choose either, so the caller takes numpy's.
py::object project_polyline(const Arr& points, const Arr& line, const Arr& s_vertices) {
  int64_t n, m;
  const double* p = points_of(points, n);
  const double* v = points_of(line, m);
  if (m < 2 || s_vertices.ndim() != 1 || s_vertices.shape(0) != m)
    throw std::invalid_argument("line must be (M, 3), M >= 2, with M arc lengths");
  const double* sv = s_vertices.data();
  std::vector<double> ab(3 * (m - 1)), len2(m - 1), len(m - 1);
  for (int64_t j = 0; j + 1 < m; ++j) {
    for (int a = 0; a < 3; ++a) ab[3 * j + a] = v[3 * (j + 1) + a] - v[3 * j + a];
    double l = 0.0;
    for (int a = 0; a < 3; ++a) l = l + ab[3 * j + a] * ab[3 * j + a];
    len2[j] = std::max(l, 1e-300);
    len[j] = std::sqrt(len2[j]);
  }
  py::array_t<double> s_out(n), d_out(n);
  double* so = s_out.mutable_data();
  double* dd = d_out.mutable_data();
  std::vector<std::pair<double, double>> near;  // (d2, s) of every segment for one point: the tie test
  near.reserve(m);
  for (int64_t i = 0; i < n; ++i) {
    const double* q = p + 3 * i;
    double best = std::numeric_limits<double>::infinity(), best_t = 0.0;
    int64_t best_j = 0;
    near.clear();
    for (int64_t j = 0; j + 1 < m; ++j) {
      const double* a = v + 3 * j;
      const double* e = ab.data() + 3 * j;
      double dot = 0.0;
      for (int c = 0; c < 3; ++c) dot = dot + (q[c] - a[c]) * e[c];
      const double t = std::min(1.0, std::max(0.0, dot / len2[j]));
      double d2 = 0.0;
      for (int c = 0; c < 3; ++c) {
        const double r = q[c] - (a[c] + t * e[c]);
        d2 = d2 + r * r;
      }
      near.push_back({d2, sv[j] + t * len[j]});
      if (d2 < best) {
        best = d2;
        best_t = t;
        best_j = j;
      }
    }
    so[i] = sv[best_j] + best_t * len[best_j];
    dd[i] = std::sqrt(best);
    const double tol = 1e-9 * best + 1e-300;
    for (const auto& [d2, s_j] : near)
      if (d2 <= best + tol && std::fabs(s_j - so[i]) > 1e-9) return py::none();
  }
  return py::make_tuple(s_out, d_out);
}

}  // namespace

void bind_geometry_kernels(py::module_& m) {
  m.def("curve_path", &curve_path, "order_along_curve's minimum-spanning-tree diameter path (indices)");
  m.def("project_polyline", &project_polyline, "project_onto_polyline's exact closest points (s, d)");
  m.def("gap_labels", &gap_labels, "gap_components' connected components (count, labels)");
}
