// The only translation unit that includes pinocchio (its headers dominate the build time).
//
// The model is rebuilt from the numbers of the Python model (robots/core_model.py): the same
// joint types, placements, inertias, armature and gravity, so pinocchio's algorithms compute
// here what its Python binding computes there (both call libpinocchio's instantiations).
#include "opspace/model.hpp"

#include <Eigen/Eigenvalues>
#include <Eigen/LU>
#include <cmath>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/energy.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea-derivatives.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <stdexcept>

namespace opspace {

namespace pin = pinocchio;

struct RobotModel::Impl {
  std::string name;
  pin::Model model;
  pin::Data data;
  pin::container::aligned_vector<pin::Force> fext;
  Eigen::VectorXd qx, vx, taux;  // pinocchio's dynamic vectors, reused (no allocation per call)
  pin::Data::Matrix6x J, Jd;
  pin::container::aligned_vector<pin::Inertia> built;  // the inertias as built, without a payload

  void init_workspace() {
    data = pin::Data(model);
    fext.assign(model.njoints, pin::Force::Zero());
    qx.setZero(model.nq);
    vx.setZero(model.nv);
    taux.setZero(model.nv);
    J.setZero(6, model.nv);
    Jd.setZero(6, model.nv);
  }
};

namespace {

pin::JointModel joint_model(const JointSpec& j) {
  switch (j.type) {
    case JointSpec::RX: return pin::JointModelRX();
    case JointSpec::RY: return pin::JointModelRY();
    case JointSpec::RZ: return pin::JointModelRZ();
    case JointSpec::REVOLUTE_UNALIGNED: return pin::JointModelRevoluteUnaligned(j.axis);
    case JointSpec::PX: return pin::JointModelPX();
    case JointSpec::PY: return pin::JointModelPY();
    case JointSpec::PZ: return pin::JointModelPZ();
  }
  throw std::invalid_argument("joint " + j.name + ": unsupported joint type");
}

}  // namespace

RobotModel::RobotModel(const ModelSpec& spec) : impl_(std::make_unique<Impl>()) {
  auto& m = impl_->model;
  impl_->name = spec.name;
  m.name = spec.name;
  if (spec.joints.empty() || static_cast<int>(spec.joints.size()) > kMaxJoints)
    throw std::invalid_argument("model " + spec.name + ": " + std::to_string(spec.joints.size()) +
                                " joints; this build handles 1 to " + std::to_string(kMaxJoints));
  for (const auto& j : spec.joints) {
    if (j.parent < 0 || j.parent >= m.njoints)
      throw std::invalid_argument("joint " + j.name + ": parent " + std::to_string(j.parent) + " does not exist yet");
    const auto id = m.addJoint(static_cast<pin::JointIndex>(j.parent), joint_model(j), pin::SE3(j.R, j.p), j.name);
    m.inertias[id] = pin::Inertia(j.mass, j.lever, pin::Symmetric3(j.inertia));
  }
  if (spec.armature.size() != m.nv) throw std::invalid_argument("model " + spec.name + ": armature has the wrong size");
  m.armature = spec.armature;
  m.gravity = pin::Motion(spec.gravity, Vec3::Zero());
  for (const auto& f : spec.frames) {
    if (f.parent_joint < 0 || f.parent_joint >= m.njoints)
      throw std::invalid_argument("frame " + f.name + ": no joint " + std::to_string(f.parent_joint));
    m.addFrame(pin::Frame(f.name, static_cast<pin::JointIndex>(f.parent_joint), pin::SE3(f.R, f.p), pin::BODY));
  }
  impl_->built = m.inertias;
  impl_->init_workspace();
}

RobotModel::RobotModel(const RobotModel& other) : impl_(std::make_unique<Impl>()) {
  impl_->name = other.impl_->name;
  impl_->model = other.impl_->model;
  impl_->built = other.impl_->built;
  impl_->init_workspace();
}

void RobotModel::set_payload(int frame, double mass_kg, const Vec3& com) {
  auto& I = *impl_;
  if (frame < 0 || frame >= static_cast<int>(I.model.nframes))
    throw std::invalid_argument("set_payload: no frame " + std::to_string(frame));
  if (!(mass_kg >= 0.0) || !com.allFinite())
    throw std::invalid_argument("set_payload: the mass must be >= 0 and the centre of mass finite");
  I.model.inertias = I.built;
  if (mass_kg > 0.0) {  // as robots/description.py's with_payload: a 1 cm sphere at com in the frame
    const auto& f = I.model.frames[static_cast<size_t>(frame)];
    const pin::SE3 X = f.placement * pin::SE3(Mat3::Identity(), com);
    I.model.inertias[f.parentJoint] += X.act(pin::Inertia::FromSphere(mass_kg, 0.01));
  }
  I.init_workspace();
}

RobotModel::~RobotModel() = default;

int RobotModel::nq() const { return impl_->model.nq; }
const std::string& RobotModel::name() const { return impl_->name; }
bool RobotModel::has_frame(const std::string& name) const { return impl_->model.existFrame(name); }

int RobotModel::frame(const std::string& name) const {
  if (!impl_->model.existFrame(name))
    throw std::invalid_argument("robot '" + impl_->name + "' has no frame '" + name + "'");
  return static_cast<int>(impl_->model.getFrameId(name));
}

int RobotModel::frame_parent_joint(int frame) const {
  return static_cast<int>(impl_->model.frames[frame].parentJoint);
}

void RobotModel::frame_placement_in_joint(int frame, Mat3& R, Vec3& p) const {
  const auto& X = impl_->model.frames[frame].placement;
  R = X.rotation();
  p = X.translation();
}

double RobotModel::chain_length_m(int frame) const {
  const auto& m = impl_->model;
  double sum = 0.0;
  for (int i = 1; i < m.njoints; ++i) sum += m.jointPlacements[i].translation().norm();
  return sum + m.frames[frame].placement.translation().norm();
}

// --- dynamics ---------------------------------------------------------------------------------

void RobotModel::aba(const VecN& q, const VecN& v, const VecN& tau, VecN& qdd) {
  auto& I = *impl_;
  I.qx = q;
  I.vx = v;
  I.taux = tau;
  pin::aba(I.model, I.data, I.qx, I.vx, I.taux, I.fext, pin::Convention::LOCAL);
  qdd = I.data.ddq;
}

void RobotModel::frame_motion(const VecN& q, const VecN& v, int frame, ToolMotion& out) {
  auto& I = *impl_;
  I.qx = q;
  I.vx = v;
  pin::forwardKinematics(I.model, I.data, I.qx, I.vx);
  pin::updateFramePlacement(I.model, I.data, static_cast<pin::FrameIndex>(frame));
  const auto& X = I.data.oMf[frame];
  const pin::Motion vel = pin::getFrameVelocity(I.model, I.data, static_cast<pin::FrameIndex>(frame),
                                                pin::LOCAL_WORLD_ALIGNED);
  out.p = X.translation();
  out.R = X.rotation();
  out.v = vel.linear();
  out.w = vel.angular();
}

void RobotModel::set_frame_wrench(int frame, const Vec3& p_W, const Vec6& f) {
  auto& I = *impl_;
  const auto j = I.model.frames[frame].parentJoint;
  if (f[0] == 0.0 && f[1] == 0.0 && f[2] == 0.0 && f[3] == 0.0 && f[4] == 0.0 && f[5] == 0.0) {
    I.fext[j] = pin::Force::Zero();
    return;
  }
  const double px = p_W[0], py = p_W[1], pz = p_W[2];
  const double fx = f[0], fy = f[1], fz = f[2], tx = f[3], ty = f[4], tz = f[5];
  // about the world origin: (f, p x f + tau), the cross product written out as
  // plant_emulator/dynamics.py did (the same arithmetic, in the same order)
  Vec6 w;
  w << fx, fy, fz, (py * fz - pz * fy) + tx, (pz * fx - px * fz) + ty, (px * fy - py * fx) + tz;
  I.fext[j] = I.data.oMi[j].actInv(pin::Force(w));
}

void RobotModel::clear_wrench() {
  for (auto& f : impl_->fext) f.setZero();
}

void RobotModel::frame_placements(const VecN& q, int f1, int f2, Mat3& R1, Vec3& p1, Mat3& R2, Vec3& p2) {
  auto& I = *impl_;
  I.qx = q;
  pin::forwardKinematics(I.model, I.data, I.qx);
  pin::updateFramePlacement(I.model, I.data, static_cast<pin::FrameIndex>(f1));
  pin::updateFramePlacement(I.model, I.data, static_cast<pin::FrameIndex>(f2));
  R1 = I.data.oMf[f1].rotation();
  p1 = I.data.oMf[f1].translation();
  R2 = I.data.oMf[f2].rotation();
  p2 = I.data.oMf[f2].translation();
}

double RobotModel::kinetic_energy(const VecN& q, const VecN& v) {
  const MatN M = mass_matrix(q);
  return 0.5 * v.dot(M * v);
}

double RobotModel::potential_energy(const VecN& q) {
  auto& I = *impl_;
  I.qx = q;
  return pin::computePotentialEnergy(I.model, I.data, I.qx);
}

// --- quantities -------------------------------------------------------------------------------

void RobotModel::kinematics(const VecN& q, int frame, Vec3& p, Mat3& R, Mat6N& J) {
  auto& I = *impl_;
  I.qx = q;
  pin::computeJointJacobians(I.model, I.data, I.qx);
  pin::updateFramePlacement(I.model, I.data, static_cast<pin::FrameIndex>(frame));
  p = I.data.oMf[frame].translation();
  R = I.data.oMf[frame].rotation();
  I.J.setZero();
  pin::getFrameJacobian(I.model, I.data, static_cast<pin::FrameIndex>(frame), pin::LOCAL_WORLD_ALIGNED, I.J);
  J = I.J;
}

MatN RobotModel::mass_matrix(const VecN& q) {
  auto& I = *impl_;
  I.qx = q;
  pin::crba(I.model, I.data, I.qx, pin::Convention::LOCAL);
  MatN A = I.data.M;
  const int n = I.model.nv;
  for (int r = 1; r < n; ++r)
    for (int c = 0; c < r; ++c) A(r, c) = A(c, r);  // crba fills the upper triangle
  return A;
}

double largest_eigenvalue_sym3(const Mat3& M) {
  const double a = M(0, 0), b = M(0, 1), c = M(0, 2), d = M(1, 1), e = M(1, 2), f = M(2, 2);
  const double off = b * b + c * c + e * e;
  const double tr3 = (a + d + f) / 3.0;
  const double da = a - tr3, dd = d - tr3, df = f - tr3;
  const double p2 = da * da + dd * dd + df * df + 2.0 * off;
  if (p2 <= 1e-300) return tr3;  // a multiple of the identity
  const double p = std::sqrt(p2 / 6.0);
  const double det = da * (dd * df - e * e) - b * (b * df - e * c) + c * (b * e - dd * c);
  const double r = std::min(1.0, std::max(-1.0, det / (2.0 * p * p * p)));
  return tr3 + 2.0 * p * std::cos(std::acos(r) / 3.0);
}

template <int M>
void inverse_with_singularities(const Eigen::Matrix<double, M, M>& L_inv_in, const SingularityPolicy& policy,
                                Eigen::Matrix<double, M, M>& Lam, Eigen::Matrix<double, M, M>& P, double& s_ratio,
                                int& attenuated) {
  using MatM = Eigen::Matrix<double, M, M>;
  using VecM = Eigen::Matrix<double, M, 1>;
  const MatM L_inv = 0.5 * (L_inv_in + L_inv_in.transpose());
  Eigen::SelfAdjointEigenSolver<MatM> eig(L_inv);  // ascending
  const VecM s = eig.eigenvalues();
  const MatM U = eig.eigenvectors();
  s_ratio = s[0] / std::max(s[M - 1], 1e-300);
  if (!policy.enabled) {
    // numpy's pinv(hermitian=True): eigenvalues below rcond * max |s| dropped
    const double cutoff = 1e-15 * s.cwiseAbs().maxCoeff();
    VecM inv_s;
    for (int i = 0; i < M; ++i) inv_s[i] = std::abs(s[i]) > cutoff ? 1.0 / s[i] : 0.0;
    const MatM L = U * inv_s.asDiagonal() * U.transpose();
    Lam = 0.5 * (L + L.transpose());
    P.setIdentity();
    attenuated = 0;
    return;
  }
  // the threshold of each eigenvector: that of the block it mostly lives in (its weight in a
  // block: the sum of its squared entries over the block's rows); one block: the largest eigenvalue
  VecM scale;
  if (M == 3) {
    scale.setConstant(std::max(s[M - 1], 1e-12));
  } else {
    scale.setZero();
    for (int b = 0; b < M; b += 3) {
      const Mat3 block = L_inv.template block<3, 3>(b, b);
      const double lam = std::max(largest_eigenvalue_sym3(block), 1e-12);
      for (int col = 0; col < M; ++col) scale[col] += lam * U.template block<3, 1>(b, col).squaredNorm();
    }
  }
  VecM w, inv_s;
  attenuated = 0;
  for (int i = 0; i < M; ++i) {
    const double lo = policy.s_lo * scale[i], hi = policy.s_hi * scale[i];
    const double u = std::min(std::max((s[i] - lo) / (hi - lo), 0.0), 1.0);
    w[i] = u * u * (3.0 - 2.0 * u);
    inv_s[i] = w[i] > 0.0 ? w[i] / std::max(s[i], 1e-300) : 0.0;
    attenuated += w[i] < 1.0 - 1e-12 ? 1 : 0;
  }
  const MatM L = U * inv_s.asDiagonal() * U.transpose();
  Lam = 0.5 * (L + L.transpose());
  P = U * w.asDiagonal() * U.transpose();
}

template void inverse_with_singularities<3>(const Mat3&, const SingularityPolicy&, Mat3&, Mat3&, double&, int&);
template void inverse_with_singularities<6>(const Mat6&, const SingularityPolicy&, Mat6&, Mat6&, double&, int&);

void RobotModel::evaluate(const VecN& q, int frame, const SingularityPolicy& policy, bool derivatives,
                          Coefficients& c) {
  auto& I = *impl_;
  auto& m = I.model;
  auto& d = I.data;
  const int n = m.nv;
  const int np = pairs_of(n);
  const auto fid = static_cast<pin::FrameIndex>(frame);
  c.n = n;
  c.q = q;
  c.has_derivatives = derivatives;
  if (derivatives) {  // dJ6/dq_i by central differences (truncation error ~eps^2 ~ 1e-12)
    const double eps = 1e-6;
    Vec3 p;
    Mat3 R;
    Mat6N Jp, Jm;
    for (int i = 0; i < n; ++i) {
      VecN qp = q, qm = q;
      qp[i] += eps;
      qm[i] -= eps;
      kinematics(qp, frame, p, R, Jp);
      kinematics(qm, frame, p, R, Jm);
      c.dJ[i] = (Jp - Jm) / (2 * eps);
    }
  }
  // b and h at every e_k, and the pair terms: both are bilinear in qd (b = C(q, qd) qd, h =
  // Jdot(q, qd) qd), so n evaluations of C(q, e_k), Jdot(q, e_k) give them all
  MatN b_unit(n, n);
  Mat6N h_unit(6, n);
  MatNP b_pair(n, np);
  Mat6P h_pair(6, np);
  MatN Cs[kMaxJoints];
  Mat6N Jds[kMaxJoints];
  I.qx = q;
  for (int k = 0; k < n; ++k) {
    I.vx.setZero();
    I.vx[k] = 1.0;
    Cs[k] = pin::computeCoriolisMatrix(m, d, I.qx, I.vx);
    pin::computeJointJacobiansTimeVariation(m, d, I.qx, I.vx);
    I.Jd.setZero();
    pin::getFrameJacobianTimeVariation(m, d, fid, pin::LOCAL_WORLD_ALIGNED, I.Jd);
    Jds[k] = I.Jd;
  }
  for (int i = 0; i < n; ++i) {
    b_unit.col(i) = Cs[i].col(i);
    h_unit.col(i) = Jds[i].col(i);
  }
  int k = 0;
  for (int i = 0; i < n; ++i)
    for (int j = i + 1; j < n; ++j, ++k) {
      b_pair.col(k) = Cs[i].col(j) + Cs[j].col(i);
      h_pair.col(k) = Jds[i].col(j) + Jds[j].col(i);
    }
  kinematics(q, frame, c.p_WE, c.R_WE, c.J6);
  // d log w6 / dq_k = 1/2 tr(M^-1 dM/dq_k) = tr(M^-1 J6 dJ6_k^T), M = J6 J6^T + floor I, with
  // dJ6/dq_k = Jdot(q, e_k) (the time variation at qd = e_k, exactly)
  {
    const Mat6 M = c.J6 * c.J6.transpose() + kManipulabilityFloor * Mat6::Identity();
    const Mat6N MiJ = M.ldlt().solve(c.J6);
    c.grad_log_w6.resize(n);
    for (int i = 0; i < n; ++i) c.grad_log_w6[i] = MiJ.cwiseProduct(Jds[i]).sum();
  }
  c.A = mass_matrix(q);
  const MatN Ai = c.A.inverse();
  c.A_inv = 0.5 * (Ai + Ai.transpose());
  I.qx = q;
  c.g = pin::computeGeneralizedGravity(m, d, I.qx);
  if (derivatives) {
    pin::Data::MatrixXs dg = pin::Data::MatrixXs::Zero(n, n);
    pin::computeGeneralizedGravityDerivatives(m, d, I.qx, dg);
    c.dg = dg;
  }
  const Mat6 L6_inv = c.J6 * c.A_inv * c.J6.transpose();
  inverse_with_singularities<6>(L6_inv, policy, c.Lambda6, c.P6, c.sigma_min6, c.singular_dims6);
  const Mat3N J3 = c.J6.topRows<3>();
  const Mat3 L3_inv = J3 * c.A_inv * J3.transpose();
  double ratio3;
  int dims3;
  inverse_with_singularities<3>(L3_inv, policy, c.Lambda3, c.P3, ratio3, dims3);
  const MatN6 JtL6 = c.J6.transpose() * c.Lambda6;
  const MatN3 JtL3 = J3.transpose() * c.Lambda3;
  c.C6 = b_unit - JtL6 * h_unit;
  c.B6 = b_pair - JtL6 * h_pair;
  c.C3 = b_unit - JtL3 * h_unit.topRows<3>();
  c.B3 = b_pair - JtL3 * h_pair.topRows<3>();
  c.Bj = b_pair;
  c.Cj = b_unit;
}

}  // namespace opspace
