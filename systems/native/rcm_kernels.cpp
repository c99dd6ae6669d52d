// The planner's batched damped Newton (rcm/fastkin.py solve_poses) in C++: the same iteration, row by row.
//
// fastkin.solve_poses runs one numpy operator at a time over (N, 7, 7) stacks of a few tens of rows, so its
// time is the operators' overhead, not the arithmetic (7 joint transforms, a 6 x 7 Jacobian and a 7 x 7
// solve per row and step). Here each row's step is plain loops over doubles. The kinematics are computed in
// the order fastkin's are (A_k Rz(q_k) per joint, then one 4 x 4 product per joint; no fused multiply-add:
// built with -ffp-contract=off); the linear solves are Gaussian elimination with partial pivoting, like
// LAPACK's, so the results agree with numpy's to rounding (tests/test_rcm_native.py).

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <vector>

#include "chain_math.h"

namespace py = pybind11;
using lapclip_native::chain_pose;
using lapclip_native::mat4;
using lapclip_native::solve;

namespace {

using Arr = py::array_t<double, py::array::c_style | py::array::forcecast>;

struct Chain {
  const double* A;     // (7, 4, 4) each joint's fixed pose in its parent
  const double* X_LT;  // (4, 4) the tip frame on the last link
};

// Tip rotation R (3 x 3), position p (3) and Jacobian Jt (6 x 7, rows [w; v]) of q (7).
void tip_and_jacobian(const Chain& ch, const double* q, double* R, double* p, double* Jt) {
  double X[16], T[16], z[7][3], o[7][3];
  chain_pose(ch.A, q, X, z, o);
  mat4(X, ch.X_LT, T);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) R[r * 3 + c] = T[r * 4 + c];
    p[r] = T[r * 4 + 3];
  }
  for (int k = 0; k < 7; ++k) {
    const double rx = p[0] - o[k][0], ry = p[1] - o[k][1], rz = p[2] - o[k][2];
    Jt[0 * 7 + k] = z[k][0];
    Jt[1 * 7 + k] = z[k][1];
    Jt[2 * 7 + k] = z[k][2];
    Jt[3 * 7 + k] = z[k][1] * rz - z[k][2] * ry;
    Jt[4 * 7 + k] = z[k][2] * rx - z[k][0] * rz;
    Jt[5 * 7 + k] = z[k][0] * ry - z[k][1] * rx;
  }
}

// Rotation vector w with exp([w]) R_A = R_D (fastkin.rotation_errors).
void rotation_error(const double* RA, const double* RD, double* w) {
  double R[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      double s = RD[i * 3] * RA[j * 3];
      for (int k = 1; k < 3; ++k) s = s + RD[i * 3 + k] * RA[j * 3 + k];
      R[i * 3 + j] = s;
    }
  const double v0 = R[7] - R[5], v1 = R[2] - R[6], v2 = R[3] - R[1];
  const double c = std::min(1.0, std::max(-1.0, (R[0] + R[4] + R[8] - 1.0) * 0.5));
  const double angle = std::acos(c);
  const double s = std::sin(angle);
  const double f = std::min(s > 1e-9 ? angle / (2.0 * std::max(s, 1e-9)) : 0.5, 10.0);
  w[0] = v0 * f;
  w[1] = v1 * f;
  w[2] = v2 * f;
}

inline double norm3(const double* x) { return std::sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]); }

}  // namespace

// fastkin.solve_poses (see there for every argument); returns (Q, converged, e_p, e_r, T or None).
py::tuple solve_poses(Arr A, Arr X_LT, Arr Q0, Arr R_d, Arr p_d, int joint, Arr value, int iterations, double tol_m,
                      double tol_rad, double max_step, double damping, int give_up_after, double give_up_error,
                      bool tangents, py::object groups_obj, double step_tol, bool give_up_stalled) {
  const py::ssize_t N = Q0.shape(0);
  if (A.size() != 7 * 16 || X_LT.size() != 16 || Q0.ndim() != 2 || Q0.shape(1) != 7 || R_d.size() != N * 9 ||
      p_d.size() != N * 3 || value.size() != N)
    throw std::invalid_argument("solve_poses: shapes of the chain, seeds, poses or values disagree");
  std::vector<long long> groups;
  const bool use_groups = !groups_obj.is_none();
  if (use_groups) {
    auto g = py::array_t<long long, py::array::c_style | py::array::forcecast>(groups_obj);
    if (g.size() != N) throw std::invalid_argument("solve_poses: one group per row");
    groups.assign(g.data(), g.data() + N);
  }
  const Chain ch{A.data(), X_LT.data()};
  Arr Q({N, (py::ssize_t)7});
  py::array_t<bool> conv_a(N);
  Arr e_p_a(N), e_r_a(N);
  Arr T_a(tangents ? std::vector<py::ssize_t>{N, 7} : std::vector<py::ssize_t>{0, 7});
  double* q = Q.mutable_data();
  std::copy(Q0.data(), Q0.data() + N * 7, q);
  bool* conv = conv_a.mutable_data();
  double *e_p = e_p_a.mutable_data(), *e_r = e_r_a.mutable_data();
  double* T = tangents ? T_a.mutable_data() : nullptr;
  const double* Rd = R_d.data();
  const double* pd = p_d.data();
  const double* val = value.data();
  const double inf = std::numeric_limits<double>::infinity();
  std::vector<char> done(N, 0), ok(N, 0), go(N, 0);
  std::vector<double> Jts(N * 42), ws(N * 3), dps(N * 3);
  for (py::ssize_t i = 0; i < N; ++i) {
    conv[i] = false;
    e_p[i] = e_r[i] = inf;
    if (T)
      for (int j = 0; j < 7; ++j) T[i * 7 + j] = std::nan("");
  }
  // The matrix of a row's Newton system: rows 0-5 the Jacobian, row 6 the held joint (if any).
  auto system_of = [&](py::ssize_t i, double* Am) {
    const double* Jt = Jts.data() + i * 42;
    for (int r = 0; r < 6; ++r)
      for (int c = 0; c < 7; ++c) Am[r * 7 + c] = Jt[r * 7 + c];
    for (int c = 0; c < 7; ++c) Am[6 * 7 + c] = c == joint ? 1.0 : 0.0;
  };
  auto tangent = [&](py::ssize_t i) {
    double Am[49], e7[7] = {0, 0, 0, 0, 0, 0, 1};
    system_of(i, Am);
    for (int d = 0; d < 7; ++d) Am[d * 7 + d] += damping;
    solve(Am, e7, 7);
    std::copy(e7, e7 + 7, T + i * 7);
  };
  for (int it = 0; it <= iterations; ++it) {
    bool any = false;
    for (py::ssize_t i = 0; i < N; ++i) any |= !done[i];
    if (!any) break;
    bool any_go = false;
    std::vector<py::ssize_t> live;
    for (py::ssize_t i = 0; i < N; ++i)
      if (!done[i]) live.push_back(i);
    std::vector<double> before(N);
    for (py::ssize_t i : live) {
      double R[9], p[3];
      double* qi = q + i * 7;
      tip_and_jacobian(ch, qi, R, p, Jts.data() + i * 42);
      rotation_error(R, Rd + i * 9, ws.data() + i * 3);
      for (int r = 0; r < 3; ++r) dps[i * 3 + r] = pd[i * 3 + r] - p[r];
      const double ep = norm3(dps.data() + i * 3), er = norm3(ws.data() + i * 3);
      before[i] = e_p[i] + e_r[i];
      e_p[i] = ep;
      e_r[i] = er;
      ok[i] = ep < tol_m && er < tol_rad && (joint < 0 || std::fabs(qi[joint] - val[i]) < 1e-9);
    }
    for (py::ssize_t i : live)
      if (ok[i]) {
        if (T) tangent(i);
        conv[i] = true;
        done[i] = 1;
      }
    if (use_groups) {  // one solution per group is enough: the rest stop
      std::vector<long long> solved;
      for (py::ssize_t i : live)
        if (ok[i]) solved.push_back(groups[i]);
      if (!solved.empty())
        for (py::ssize_t i = 0; i < N; ++i)
          if (std::find(solved.begin(), solved.end(), groups[i]) != solved.end()) done[i] = 1;
    }
    for (py::ssize_t i : live) {
      go[i] = 0;
      if (ok[i]) continue;
      bool stuck = it >= give_up_after && (e_p[i] > give_up_error || e_r[i] > give_up_error);
      if (give_up_stalled) stuck |= it >= give_up_after && (e_p[i] + e_r[i] > 0.9 * before[i]);
      if (stuck) {
        done[i] = 1;
        continue;
      }
      go[i] = 1;
      any_go = true;
    }
    if (it == iterations || !any_go) break;
    for (py::ssize_t i : live) {
      if (!go[i]) continue;
      double* qi = q + i * 7;
      const double* Jt = Jts.data() + i * 42;
      const double* w = ws.data() + i * 3;
      const double* dp = dps.data() + i * 3;
      double dq[7];
      double Am[49];
      if (joint < 0) {  // minimum-norm damped least squares: dq = J^T (J J^T + damping I)^-1 r
        double JJ[36], r[6] = {w[0], w[1], w[2], dp[0], dp[1], dp[2]};
        for (int a = 0; a < 6; ++a)
          for (int b = 0; b < 6; ++b) {
            double s = Jt[a * 7] * Jt[b * 7];
            for (int k = 1; k < 7; ++k) s = s + Jt[a * 7 + k] * Jt[b * 7 + k];
            JJ[a * 6 + b] = s + (a == b ? damping : 0.0);
          }
        solve(JJ, r, 6);
        for (int k = 0; k < 7; ++k) {
          double s = Jt[k] * r[0];
          for (int a = 1; a < 6; ++a) s = s + Jt[a * 7 + k] * r[a];
          dq[k] = s;
        }
      } else {
        double r[7] = {w[0], w[1], w[2], dp[0], dp[1], dp[2], val[i] - qi[joint]};
        system_of(i, Am);
        if (damping > 1e-8) {  // Levenberg-Marquardt: (A^T A + damping I) dq = A^T r
          double AtA[49], Atr[7];
          for (int a = 0; a < 7; ++a) {
            for (int b = 0; b < 7; ++b) {
              double s = Am[a] * Am[b];
              for (int k = 1; k < 7; ++k) s = s + Am[k * 7 + a] * Am[k * 7 + b];
              AtA[a * 7 + b] = s + (a == b ? damping : 0.0);
            }
            double s = Am[a] * r[0];
            for (int k = 1; k < 7; ++k) s = s + Am[k * 7 + a] * r[k];
            Atr[a] = s;
          }
          solve(AtA, Atr, 7);
          std::copy(Atr, Atr + 7, dq);
        } else {
          double Ad[49];
          std::copy(Am, Am + 49, Ad);
          for (int d = 0; d < 7; ++d) Ad[d * 7 + d] += damping;
          std::copy(r, r + 7, dq);
          solve(Ad, dq, 7);
        }
      }
      double big = 0.0;
      for (int k = 0; k < 7; ++k) big = std::max(big, std::fabs(dq[k]));
      const double scale = std::min(1.0, max_step / std::max(big, 1e-12));
      for (int k = 0; k < 7; ++k) qi[k] += dq[k] * scale;
      if (step_tol > 0.0 && joint >= 0 && big < step_tol) {
        conv[i] = true;
        done[i] = 1;
        if (T) tangent(i);  // the tangent from this step's matrix (the Jacobian before the step)
      }
    }
  }
  return py::make_tuple(Q, conv_a, e_p_a, e_r_a, tangents ? py::object(T_a) : py::object(py::none()));
}

void bind_rcm_kernels(py::module_& m) {
  m.def("solve_poses", &solve_poses, "the planner's batched damped Newton (rcm/fastkin.py solve_poses)");
}
