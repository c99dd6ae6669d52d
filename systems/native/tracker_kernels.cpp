// The RCM controller's 1 kHz tracking step (rcm/controller.py RcmTracker._track) in C++.
//
// One call does what the Python step does with Drake's kinematics, numpy and OSQP: the plan's reference at
// the step's time (plan_table.PlanTable.at), the measured RCM error, the tip pose and the Jacobians at the
// commanded configuration (kinematics.RcmKinematics.evaluate_raw; here from the joint chain, as
// rcm/fastkin.py reads it from the plant), the tracking errors, and the RCM diff-IK QP (rcm/qp.py, the same
// cost, RCM rows and joint bounds). The QP is solved exactly by an active-set method on the 7 joint
// velocities (each iteration one KKT solve of at most 9 x 9): its solution is the one OSQP approaches to its
// tolerance (1e-6), and its optimality (bounds, RCM rows, multipliers' signs) is checked before it is used;
// where the method does not settle, the caller takes the Python path with OSQP
// (tests/test_rcm_native_step.py compares the two).

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <vector>

#include "chain_math.h"

namespace py = pybind11;
using lapclip_native::chain_pose;
using lapclip_native::mat4;

namespace {

using Arr = py::array_t<double, py::array::c_style | py::array::forcecast>;

const double* checked(const Arr& a, py::ssize_t size, const char* what) {
  if (a.size() != size) throw std::invalid_argument(std::string(what) + ": wrong size");
  return a.data();
}

// Rotation vector w with exp([w]) R_A = R_D, |w| <= pi (kinematics.rotation_error_floats, near pi included).
void rotation_log(const double* RA, const double* RD, double* w) {
  double R[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) R[i * 3 + j] = RD[i * 3] * RA[j * 3] + RD[i * 3 + 1] * RA[j * 3 + 1] +
                                               RD[i * 3 + 2] * RA[j * 3 + 2];
  double c = ((R[0] + R[4] + R[8]) - 1.0) * 0.5;
  if (c != c) {
    w[0] = w[1] = w[2] = NAN;
    return;
  }
  c = std::min(1.0, std::max(-1.0, c));
  const double angle = std::acos(c);
  const double vx = R[7] - R[5], vy = R[2] - R[6], vz = R[3] - R[1];
  const double s = std::sin(angle);
  if (s > 1e-6) {
    const double f = angle / (2.0 * s);
    w[0] = vx * f, w[1] = vy * f, w[2] = vz * f;
    return;
  }
  if (angle < 1e-3) {
    w[0] = 0.5 * vx, w[1] = 0.5 * vy, w[2] = 0.5 * vz;
    return;
  }
  // Near pi: the axis from the symmetric part.
  double axis[3];
  int k = 0;
  for (int i = 0; i < 3; ++i) {
    axis[i] = std::sqrt(std::max((R[i * 4] - c) / (1.0 - c), 0.0));
    if (axis[i] > axis[k]) k = i;
  }
  for (int i = 0; i < 3; ++i)
    if (i != k) axis[i] = std::copysign(axis[i], 0.5 * (R[k * 3 + i] + R[i * 3 + k]));
  const double nrm = std::sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
  for (int i = 0; i < 3; ++i) w[i] = axis[i] / nrm * angle;
}

// exp([w]) (Rodrigues), the identity for |w| < 1e-12 (plan_table._exp_so3_of).
bool exp_so3(double wx, double wy, double wz, double* E) {
  const double th = std::sqrt(wx * wx + wy * wy + wz * wz);
  if (th < 1e-12) return false;
  const double x = wx / th, y = wy / th, z = wz / th, s = std::sin(th), c1 = 1.0 - std::cos(th);
  const double xy = c1 * (x * y), xz = c1 * (x * z), yz = c1 * (y * z);
  E[0] = 1.0 - c1 * (y * y + z * z), E[1] = xy - s * z, E[2] = xz + s * y;
  E[3] = xy + s * z, E[4] = 1.0 - c1 * (x * x + z * z), E[5] = yz - s * x;
  E[6] = xz - s * y, E[7] = yz + s * x, E[8] = 1.0 - c1 * (x * x + y * y);
  return true;
}

// One plan's interpolation data (plan_table.PlanTable), copied once.
struct Table {
  int K = 0;
  std::vector<double> t, q, p, R, w, V;  // t (K), q (K, 7), p (K, 3), R (K, 9), w (K - 1, 3), V (K - 1, 6)

  Table(Arr t_s, Arr q_, Arr p_, Arr R_, Arr w_, Arr V_) {
    K = static_cast<int>(t_s.size());
    if (K < 2) throw std::invalid_argument("a plan table needs at least 2 samples");
    t.assign(t_s.data(), t_s.data() + K);
    q.assign(checked(q_, 7 * K, "q"), q_.data() + 7 * K);
    p.assign(checked(p_, 3 * K, "p_WT"), p_.data() + 3 * K);
    R.assign(checked(R_, 9 * K, "R_WT"), R_.data() + 9 * K);
    w.assign(checked(w_, 3 * (K - 1), "w"), w_.data() + 3 * (K - 1));
    V.assign(checked(V_, 6 * (K - 1), "V_ff"), V_.data() + 6 * (K - 1));
  }

  // Reference at plan time tau: q_ref (7), p_ref (3), R_ref (9), V_ff (6); returns the segment (phase) index.
  int at(double tau, double* q_ref, double* p_ref, double* R_ref, double* V_ff) const {
    if (tau >= t[K - 1]) {
      std::copy(&q[7 * (K - 1)], &q[7 * K], q_ref);
      std::copy(&p[3 * (K - 1)], &p[3 * K], p_ref);
      std::copy(&R[9 * (K - 1)], &R[9 * K], R_ref);
      std::fill(V_ff, V_ff + 6, 0.0);
      return K - 1;
    }
    int k = static_cast<int>(std::upper_bound(t.begin(), t.end(), tau) - t.begin()) - 1;
    k = std::max(0, std::min(k, K - 2));
    const double h = t[k + 1] - t[k];
    const double a = h > 0 ? (tau - t[k]) / h : 0.0;
    for (int j = 0; j < 7; ++j) q_ref[j] = q[7 * k + j] + a * (q[7 * (k + 1) + j] - q[7 * k + j]);
    for (int j = 0; j < 3; ++j) p_ref[j] = p[3 * k + j] + a * (p[3 * (k + 1) + j] - p[3 * k + j]);
    double E[9];
    const double* Rk = &R[9 * k];
    if (exp_so3(a * w[3 * k], a * w[3 * k + 1], a * w[3 * k + 2], E)) {
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
          R_ref[i * 3 + j] = E[i * 3] * Rk[j] + E[i * 3 + 1] * Rk[3 + j] + E[i * 3 + 2] * Rk[6 + j];
    } else {
      std::copy(Rk, Rk + 9, R_ref);
    }
    std::copy(&V[6 * k], &V[6 * k + 6], V_ff);
    return k;
  }
};

// The tracker's constants: the chain, the tool's frames, the limits and the QP's weights.
struct Core {
  double A[7 * 16], X_LS[16], R_ST[9], p_ST[3];
  double q_min[7], q_max[7], v_max[7], Q[6];
  double dt, eps, w_c, k_c, k_rcm;

  Core(Arr A_, Arr X_LS_, Arr R_ST_, Arr p_ST_, Arr q_min_, Arr q_max_, Arr v_max_, Arr Q_, double dt_,
       double eps_, double w_c_, double k_c_, double k_rcm_)
      : dt(dt_), eps(eps_), w_c(w_c_), k_c(k_c_), k_rcm(k_rcm_) {
    std::copy_n(checked(A_, 7 * 16, "A"), 7 * 16, A);
    std::copy_n(checked(X_LS_, 16, "X_LS"), 16, X_LS);
    std::copy_n(checked(R_ST_, 9, "R_ST"), 9, R_ST);
    std::copy_n(checked(p_ST_, 3, "p_ST"), 3, p_ST);
    std::copy_n(checked(q_min_, 7, "q_min"), 7, q_min);
    std::copy_n(checked(q_max_, 7, "q_max"), 7, q_max);
    std::copy_n(checked(v_max_, 7, "v_max"), 7, v_max);
    std::copy_n(checked(Q_, 6, "task_weight"), 6, Q);
    if (!(dt > 0)) throw std::invalid_argument("dt must be > 0");
  }

  // Shaft frame S (R_WS 9, p_WS 3) and, with z / o, each joint's axis and origin in W.
  void shaft(const double* q, double* R_WS, double* p_WS, double (*z)[3], double (*o)[3]) const {
    double X[16], T[16];
    chain_pose(A, q, X, z, o);
    mat4(X, X_LS, T);
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) R_WS[r * 3 + c] = T[r * 4 + c];
      p_WS[r] = T[r * 4 + 3];
    }
  }

  // Lateral RCM error e = p_C - p_P (3) of the shaft (R_WS, p_WS); returns lam, the distance S -> P.
  static double rcm_of(const double* R_WS, const double* p_WS, const double* p_WR, double* e) {
    const double nx = R_WS[2], ny = R_WS[5], nz = R_WS[8];
    const double dx = p_WR[0] - p_WS[0], dy = p_WR[1] - p_WS[1], dz = p_WR[2] - p_WS[2];
    const double lam = dx * nx + dy * ny + dz * nz;
    e[0] = dx - lam * nx, e[1] = dy - lam * ny, e[2] = dz - lam * nz;
    return lam;
  }

  // The QP of rcm/qp.py RcmQp.solve, exactly: returns the iterations, or -1 where the active set does not
  // settle to a verified optimum (the caller then takes OSQP).
  int qp(const double* J_T, const double* V_des, const double* C, const double* d, const double* q,
         const double* q_nom, double* v) const {
    double H[49], g[7], lo[7], hi[7];
    for (int i = 0; i < 7; ++i) {
      for (int j = 0; j < 7; ++j) {
        double s = 0.0;
        for (int r = 0; r < 6; ++r) s += Q[r] * J_T[r * 7 + i] * J_T[r * 7 + j];
        H[i * 7 + j] = s;
      }
      H[i * 7 + i] += eps + w_c;
      double s = 0.0;
      for (int r = 0; r < 6; ++r) s += J_T[r * 7 + i] * (-Q[r] * V_des[r]);
      g[i] = s + (w_c * k_c) * (q[i] - q_nom[i]);
      lo[i] = std::min(std::max((q_min[i] - q[i]) / dt, -v_max[i]), v_max[i]);
      hi[i] = std::min(std::max((q_max[i] - q[i]) / dt, -v_max[i]), v_max[i]);
    }
    int fixed[7] = {0, 0, 0, 0, 0, 0, 0};  // 0 free, -1 at lo, +1 at hi
    for (int it = 1; it <= 30; ++it) {
      int free_idx[7], nf = 0;
      for (int i = 0; i < 7; ++i) {
        if (fixed[i] == 0)
          free_idx[nf++] = i;
        else
          v[i] = fixed[i] < 0 ? lo[i] : hi[i];
      }
      const int n = nf + 2;
      double K[81], b[9];
      std::fill(K, K + n * n, 0.0);
      for (int a = 0; a < nf; ++a) {
        const int i = free_idx[a];
        double s = g[i];
        for (int j = 0; j < 7; ++j)
          if (fixed[j] != 0) s += H[i * 7 + j] * v[j];
        b[a] = -s;
        for (int c = 0; c < nf; ++c) K[a * n + c] = H[i * 7 + free_idx[c]];
        K[a * n + nf] = K[nf * n + a] = C[i];
        K[a * n + nf + 1] = K[(nf + 1) * n + a] = C[7 + i];
      }
      for (int r = 0; r < 2; ++r) {
        double s = d[r];
        for (int j = 0; j < 7; ++j)
          if (fixed[j] != 0) s -= C[r * 7 + j] * v[j];
        b[nf + r] = s;
      }
      if (!lapclip_native::solve(K, b, n, 1e-14)) return -1;
      for (int a = 0; a < nf; ++a) v[free_idx[a]] = b[a];
      const double mu0 = b[nf], mu1 = b[nf + 1];
      bool changed = false;
      for (int i = 0; i < 7; ++i) {
        const double tol = 1e-12 * (1.0 + std::fabs(lo[i]) + std::fabs(hi[i]));
        if (fixed[i] == 0) {
          if (v[i] < lo[i] - tol) fixed[i] = -1, changed = true;
          else if (v[i] > hi[i] + tol) fixed[i] = 1, changed = true;
        } else {  // the bound's multiplier: r = H v + g + C' mu, >= 0 at lo, <= 0 at hi
          double r = g[i] + C[i] * mu0 + C[7 + i] * mu1;
          for (int j = 0; j < 7; ++j) r += H[i * 7 + j] * v[j];
          if ((fixed[i] < 0 && r < -1e-12) || (fixed[i] > 0 && r > 1e-12)) fixed[i] = 0, changed = true;
        }
      }
      if (!changed) {
        for (int i = 0; i < 7; ++i) {
          if (!std::isfinite(v[i])) return -1;
          v[i] = std::min(std::max(v[i], lo[i]), hi[i]);
        }
        return it;
      }
    }
    return -1;
  }

  // RcmTracker._track's arithmetic: see the file's comment. Returns (code, q_new (7), v (7), segment,
  // rcm_measured, rcm_commanded, tracking_m, tracking_rad, qp_iterations); code 0: stepped; 1: the RCM error
  // of the command is above max_rcm (nothing stepped); 2: the QP needs OSQP (nothing stepped).
  // One tracking step's results (track() returns them as a tuple; execute() writes them into the memory).
  struct Step {
    int code = 0, seg = 0, iters = 0;
    double rcm_meas = 0.0, rcm = 0.0, track_m = 0.0, track_rad = 0.0;
    double q_new[7], v[7];
  };

  py::tuple track(const Table& table, double tau, Arr q_cmd_, Arr q_meas_, Arr p_WR_, double kr, double kp,
                  double max_rcm) const {
    Step r;
    step(table, tau, checked(q_cmd_, 7, "q_cmd"), checked(q_meas_, 7, "q_meas"), checked(p_WR_, 3, "p_WR"), kr, kp,
         max_rcm, r);
    auto q_new = py::array_t<double>(7), v_out = py::array_t<double>(7);
    std::copy(r.q_new, r.q_new + 7, q_new.mutable_data());
    std::copy(r.v, r.v + 7, v_out.mutable_data());
    return py::make_tuple(r.code, q_new, v_out, r.seg, r.rcm_meas, r.rcm, r.track_m, r.track_rad, r.iters);
  }

  // Where the controller's memory vector (rcm/memory.py MemoryCodec) keeps what a tracking step changes.
  void set_memory_layout(py::array_t<long long, py::array::c_style | py::array::forcecast> lay) {
    if (lay.size() != 11) throw std::invalid_argument("memory layout: 11 offsets expected");
    const long long* l = lay.data();
    for (int i = 0; i < 11; ++i) layout[i] = static_cast<int>(l[i]);
    layout_size = 0;
    for (int i = 0; i < 11; ++i)
      layout_size = std::max<py::ssize_t>(layout_size, layout[i] + ((i == 1 || i == 2) ? 7 : 1));
  }

  // The executing controller's step on its memory vector (RcmTracker.step with the mode "executing", STOP
  // not pressed, the running plan on the input, tau before the plan's end): the measured state's checks
  // (finite, no jump beyond max_dev from the command, not stale beyond stale_steps), the tracking step, and
  // the memory's new numbers written into mem_out (a copy of mem) and the new command into q_out (both may be
  // views of the update's discrete state). Returns 0 when stepped; 1 (nothing written) where any check or the
  // step itself needs the Python path (which then does the whole step again).
  int execute(const Table& table, double tau, double duration, Arr x_, Arr q_cmd_, Arr mem_,
              py::array_t<double, py::array::c_style> mem_out_, py::array_t<double, py::array::c_style> q_out_,
              Arr phase_handles_, double solved_handle, double max_dev, double stale_steps, Arr p_WR_, double kr,
              double kp, double max_rcm) const {
    if (layout_size == 0) throw std::logic_error("execute: set_memory_layout first");
    const double* x = checked(x_, 14, "x");
    const double* q_cmd = checked(q_cmd_, 7, "q_cmd");
    const double* mem = mem_.data();
    if (mem_.size() < layout_size || mem_out_.size() != mem_.size() || q_out_.size() != 7)
      throw std::invalid_argument("execute: memory vectors of the wrong size");
    auto fallback = [] { return 1; };
    for (int i = 0; i < 14; ++i)
      if (!std::isfinite(x[i])) return fallback();
    const int QL = layout[1], V = layout[2];
    double dev = 0.0;
    bool same = true;
    for (int i = 0; i < 7; ++i) {
      dev = std::max(dev, std::fabs(x[i] - q_cmd[i]));
      same = same && x[i] == mem[QL + i];
    }
    if (!(dev <= max_dev)) return fallback();
    const double stale = same ? mem[layout[0]] + 1.0 : 0.0;
    if (stale > stale_steps) return fallback();
    Step r;
    step(table, tau, q_cmd, x, checked(p_WR_, 3, "p_WR"), kr, kp, max_rcm, r);
    if (r.code != 0 || r.seg < 0 || r.seg >= phase_handles_.size()) return fallback();
    double* out = mem_out_.mutable_data();
    std::copy(mem, mem + mem_.size(), out);
    out[layout[0]] = stale;
    for (int i = 0; i < 7; ++i) out[QL + i] = x[i], out[V + i] = r.v[i];
    out[layout[3]] = r.rcm_meas;
    const double old_max = mem[layout[4]];
    out[layout[4]] = r.rcm_meas > old_max ? r.rcm_meas : old_max;  // Python's max(old, new)
    out[layout[5]] = r.rcm, out[layout[6]] = r.track_m, out[layout[7]] = r.track_rad;
    out[layout[8]] = phase_handles_.data()[r.seg];
    out[layout[9]] = duration > 0.0 ? std::min(1.0, tau / duration) : 1.0;
    out[layout[10]] = solved_handle;
    std::copy(r.q_new, r.q_new + 7, q_out_.mutable_data());
    return 0;
  }

 private:
  // STALE, Q_LAST, V, RCM_MEASURED, MAX_RCM, RCM, TRACKING_M, TRACKING_RAD, PHASE, PROGRESS, SOLVER.
  int layout[11] = {0};
  py::ssize_t layout_size = 0;

  void step(const Table& table, double tau, const double* q_cmd, const double* q_meas, const double* p_WR,
            double kr, double kp, double max_rcm, Step& r) const {
    double R_WS[9], p_WS[3], e[3], z[7][3], o[7][3];
    shaft(q_meas, R_WS, p_WS, nullptr, nullptr);
    rcm_of(R_WS, p_WS, p_WR, e);
    const double rcm_meas = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
    double q_ref[7], p_ref[3], R_ref[9], V_ff[6];
    const int seg = table.at(tau, q_ref, p_ref, R_ref, V_ff);
    shaft(q_cmd, R_WS, p_WS, z, o);
    const double lam = rcm_of(R_WS, p_WS, p_WR, e);
    const double rcm = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
    double R_WT[9], p_WT[3], p_P[3];
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j)
        R_WT[i * 3 + j] = R_WS[i * 3] * R_ST[j] + R_WS[i * 3 + 1] * R_ST[3 + j] + R_WS[i * 3 + 2] * R_ST[6 + j];
      p_WT[i] = p_WS[i] + R_WS[i * 3] * p_ST[0] + R_WS[i * 3 + 1] * p_ST[1] + R_WS[i * 3 + 2] * p_ST[2];
      p_P[i] = p_WS[i] + lam * R_WS[i * 3 + 2];
    }
    const double ex = p_ref[0] - p_WT[0], ey = p_ref[1] - p_WT[1], ez = p_ref[2] - p_WT[2];
    double rot[3];
    rotation_log(R_WT, R_ref, rot);
    const double track_m = std::sqrt(ex * ex + ey * ey + ez * ez);
    const double track_rad = std::sqrt(rot[0] * rot[0] + rot[1] * rot[1] + rot[2] * rot[2]);
    double* qn = r.q_new;
    double* v = r.v;
    std::copy(q_cmd, q_cmd + 7, qn);
    std::fill(v, v + 7, 0.0);
    r.seg = seg, r.rcm_meas = rcm_meas, r.rcm = rcm, r.track_m = track_m, r.track_rad = track_rad;
    if (rcm > max_rcm) {
      r.code = 1;
      return;
    }
    // Tip Jacobian J_T (6 x 7, rows [w; v]) and the shaft point's J_P (3 x 7): z_k x (p - o_k).
    double J_T[42], C[14], d[2], V[6];
    double b1[3], b2[3];
    {
      const double nx = R_WS[2], ny = R_WS[5], nz = R_WS[8];  // lateral basis (qp.lateral_basis_of)
      if (std::fabs(nx) < 0.9)
        b1[0] = 0.0, b1[1] = nz, b1[2] = -ny;
      else
        b1[0] = -nz, b1[1] = 0.0, b1[2] = nx;
      const double s = 1.0 / std::sqrt(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2]);
      b1[0] *= s, b1[1] *= s, b1[2] *= s;
      b2[0] = ny * b1[2] - nz * b1[1], b2[1] = nz * b1[0] - nx * b1[2], b2[2] = nx * b1[1] - ny * b1[0];
    }
    for (int k = 0; k < 7; ++k) {
      const double* zk = z[k];
      const double rx = p_WT[0] - o[k][0], ry = p_WT[1] - o[k][1], rz = p_WT[2] - o[k][2];
      J_T[0 * 7 + k] = zk[0], J_T[1 * 7 + k] = zk[1], J_T[2 * 7 + k] = zk[2];
      J_T[3 * 7 + k] = zk[1] * rz - zk[2] * ry;
      J_T[4 * 7 + k] = zk[2] * rx - zk[0] * rz;
      J_T[5 * 7 + k] = zk[0] * ry - zk[1] * rx;
      const double sx = p_P[0] - o[k][0], sy = p_P[1] - o[k][1], sz = p_P[2] - o[k][2];
      const double jx = zk[1] * sz - zk[2] * sy, jy = zk[2] * sx - zk[0] * sz, jz = zk[0] * sy - zk[1] * sx;
      C[k] = b1[0] * jx + b1[1] * jy + b1[2] * jz;
      C[7 + k] = b2[0] * jx + b2[1] * jy + b2[2] * jz;
    }
    d[0] = (b1[0] * e[0] + b1[1] * e[1] + b1[2] * e[2]) * (k_rcm / dt);
    d[1] = (b2[0] * e[0] + b2[1] * e[1] + b2[2] * e[2]) * (k_rcm / dt);
    V[0] = V_ff[0] + kr * rot[0], V[1] = V_ff[1] + kr * rot[1], V[2] = V_ff[2] + kr * rot[2];
    V[3] = V_ff[3] + kp * ex, V[4] = V_ff[4] + kp * ey, V[5] = V_ff[5] + kp * ez;
    const int iters = qp(J_T, V, C, d, q_cmd, q_ref, v);
    if (iters < 0) {
      std::fill(v, v + 7, 0.0);
      r.code = 2;
      return;
    }
    for (int i = 0; i < 7; ++i) {
      v[i] = std::min(std::max(v[i], -v_max[i]), v_max[i]);  // never a jump beyond v_max * dt
      qn[i] = q_cmd[i] + v[i] * dt;
    }
    r.code = 0, r.iters = iters;
  }
};

}  // namespace

void bind_tracker_kernels(py::module_& m) {
  py::class_<Table>(m, "TrackerTable", "one plan's interpolation data (rcm/plan_table.PlanTable)")
      .def(py::init<Arr, Arr, Arr, Arr, Arr, Arr>(), py::arg("t_s"), py::arg("q"), py::arg("p_WT"),
           py::arg("R_WT"), py::arg("w"), py::arg("V_ff"));
  py::class_<Core>(m, "TrackerCore", "the RCM controller's tracking step (rcm/controller.py RcmTracker)")
      .def(py::init<Arr, Arr, Arr, Arr, Arr, Arr, Arr, Arr, double, double, double, double, double>(),
           py::arg("A"), py::arg("X_LS"), py::arg("R_ST"), py::arg("p_ST"), py::arg("q_min"), py::arg("q_max"),
           py::arg("v_max"), py::arg("task_weight"), py::arg("dt"), py::arg("eps"), py::arg("centring_weight"),
           py::arg("centring_gain"), py::arg("rcm_gain"))
      .def("track", &Core::track, py::arg("table"), py::arg("tau"), py::arg("q_cmd"), py::arg("q_meas"),
           py::arg("p_WR"), py::arg("kr"), py::arg("kp"), py::arg("max_rcm"))
      .def("set_memory_layout", &Core::set_memory_layout, py::arg("offsets"))
      .def("execute", &Core::execute, py::arg("table"), py::arg("tau"), py::arg("duration"), py::arg("x"),
           py::arg("q_cmd"), py::arg("mem"), py::arg("mem_out"), py::arg("q_out"), py::arg("phase_handles"),
           py::arg("solved_handle"),
           py::arg("max_dev"), py::arg("stale_steps"), py::arg("p_WR"), py::arg("kr"), py::arg("kp"),
           py::arg("max_rcm"));
}
