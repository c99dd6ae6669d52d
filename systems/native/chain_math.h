// Small dense helpers shared by the RCM kernels (rcm_kernels.cpp: the planner's Newton; tracker_kernels.cpp:
// the controller's step): 4 x 4 products, the Panda's joint chain as fastkin reads it from the plant, and
// Gaussian elimination with partial pivoting (LAPACK's order, so results agree with numpy's to rounding).

#pragma once

#include <algorithm>
#include <cmath>

namespace lapclip_native {

// 4 x 4 product c = a b (row-major), summed over k in order.
inline void mat4(const double* a, const double* b, double* c) {
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      double s = a[i * 4] * b[j];
      for (int k = 1; k < 4; ++k) s = s + a[i * 4 + k] * b[k * 4 + j];
      c[i * 4 + j] = s;
    }
}

// Last link pose X (4 x 4) of the 7-joint chain A (7, 4, 4: each joint's fixed pose in its parent; axes along
// z) at q (7); with z / o also each joint's axis and origin in W. The order of fastkin.frames: A_k Rz(q_k),
// then one product per joint.
inline void chain_pose(const double* A, const double* q, double* X, double (*z)[3], double (*o)[3]) {
  double M[16], T[16];
  for (int k = 0; k < 7; ++k) {
    const double* Ak = A + 16 * k;
    const double c = std::cos(q[k]), s = std::sin(q[k]);
    for (int r = 0; r < 4; ++r) {
      M[r * 4 + 0] = c * Ak[r * 4 + 0] + s * Ak[r * 4 + 1];
      M[r * 4 + 1] = c * Ak[r * 4 + 1] - s * Ak[r * 4 + 0];
      M[r * 4 + 2] = Ak[r * 4 + 2];
      M[r * 4 + 3] = Ak[r * 4 + 3];
    }
    if (k == 0) {
      std::copy(M, M + 16, X);
    } else {
      mat4(X, M, T);
      std::copy(T, T + 16, X);
    }
    if (z)
      for (int r = 0; r < 3; ++r) z[k][r] = X[r * 4 + 2], o[k][r] = X[r * 4 + 3];
  }
}

// Solve the n x n system a x = b in place (a row-major, destroyed; b becomes x), partial pivoting. With
// min_pivot >= 0, false (a, b undefined) when a pivot's magnitude is not above it; else always true.
inline bool solve(double* a, double* b, int n, double min_pivot = -1.0) {
  for (int c = 0; c < n; ++c) {
    int piv = c;
    for (int r = c + 1; r < n; ++r)
      if (std::fabs(a[r * n + c]) > std::fabs(a[piv * n + c])) piv = r;
    if (min_pivot >= 0.0 && !(std::fabs(a[piv * n + c]) > min_pivot)) return false;
    if (piv != c) {
      for (int j = 0; j < n; ++j) std::swap(a[c * n + j], a[piv * n + j]);
      std::swap(b[c], b[piv]);
    }
    const double d = a[c * n + c];
    for (int r = c + 1; r < n; ++r) {
      const double f = a[r * n + c] / d;
      if (f == 0.0) continue;
      for (int j = c; j < n; ++j) a[r * n + j] -= f * a[c * n + j];
      b[r] -= f * b[c];
    }
  }
  for (int c = n - 1; c >= 0; --c) {
    double s = b[c];
    for (int j = c + 1; j < n; ++j) s -= a[c * n + j] * b[j];
    b[c] = s / a[c * n + c];
  }
  return true;
}

}  // namespace lapclip_native
