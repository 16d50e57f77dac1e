// Fixed-capacity Eigen types shared by every part of the core (no pinocchio here).
//
// Sizes are dynamic with a static maximum (kMaxJoints): one build serves arms of 1 to 8 joints,
// and nothing is allocated on the heap once an object exists - the cyclic paths never call malloc.
#pragma once

#include <Eigen/Core>

#include <cstdint>

namespace opspace {

constexpr int kMaxJoints = 8;
constexpr int kMaxPairs = kMaxJoints * (kMaxJoints - 1) / 2;  // eq. 13's [qd qd] products

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Vec6 = Eigen::Matrix<double, 6, 1>;
using Mat6 = Eigen::Matrix<double, 6, 6>;
using VecN = Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxJoints, 1>;
using VecP = Eigen::Matrix<double, Eigen::Dynamic, 1, 0, kMaxPairs, 1>;
using MatN = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, kMaxJoints, kMaxJoints>;
using Mat6N = Eigen::Matrix<double, 6, Eigen::Dynamic, 0, 6, kMaxJoints>;
using MatN6 = Eigen::Matrix<double, Eigen::Dynamic, 6, 0, kMaxJoints, 6>;
using Mat3N = Eigen::Matrix<double, 3, Eigen::Dynamic, 0, 3, kMaxJoints>;
using MatN3 = Eigen::Matrix<double, Eigen::Dynamic, 3, 0, kMaxJoints, 3>;
using MatNP = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, 0, kMaxJoints, kMaxPairs>;
using Mat6P = Eigen::Matrix<double, 6, Eigen::Dynamic, 0, 6, kMaxPairs>;
using Mat3P = Eigen::Matrix<double, 3, Eigen::Dynamic, 0, 3, kMaxPairs>;
using BoolN = Eigen::Array<bool, Eigen::Dynamic, 1, 0, kMaxJoints, 1>;
using IntN = Eigen::Array<int64_t, Eigen::Dynamic, 1, 0, kMaxJoints, 1>;

inline int pairs_of(int n) { return n * (n - 1) / 2; }

// eq. 13: ([qd qd], [qd^2]), the pairs (i, j), i < j, in row-major order (1,2), (1,3), ..., (n-1,n)
inline void qd_products(const VecN& qd, VecP& qq, VecN& q2) {
  const int n = static_cast<int>(qd.size());
  qq.resize(pairs_of(n));
  int k = 0;
  for (int i = 0; i < n; ++i)
    for (int j = i + 1; j < n; ++j) qq[k++] = qd[i] * qd[j];
  q2 = qd.cwiseProduct(qd);
}

}  // namespace opspace
