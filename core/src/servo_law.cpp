// The servo's pure parts (servo_law.hpp), equation for equation as their Python oracles wrote
// them (the same operations in the same order, so both round alike but for the products inside
// matrix-vector multiplications, which BLAS and Eigen sum in their own orders).
#include "opspace/servo_law.hpp"

#include <Eigen/Eigenvalues>
#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace opspace::servo {

// --- SO(3) ------------------------------------------------------------------------------------

Mat3 exp_so3(const Vec3& w) {
  const double x = w[0], y = w[1], z = w[2];
  const double th2 = x * x + y * y + z * z;
  double a, b;
  if (th2 < 1e-18) {
    a = 1.0;
    b = 0.5;
  } else {
    const double th = std::sqrt(th2);
    a = std::sin(th) / th;
    b = (1.0 - std::cos(th)) / th2;
  }
  const double bxy = b * x * y, bxz = b * x * z, byz = b * y * z;
  Mat3 R;
  R << 1.0 - b * (y * y + z * z), bxy - a * z, bxz + a * y, bxy + a * z, 1.0 - b * (x * x + z * z), byz - a * x,
      bxz - a * y, byz + a * x, 1.0 - b * (x * x + y * y);
  return R;
}

Vec3 log_so3(const Mat3& R) {
  const double c = std::min(1.0, std::max(-1.0, (R(0, 0) + R(1, 1) + R(2, 2) - 1.0) / 2.0));
  const double th = std::acos(c);
  const Vec3 v(R(2, 1) - R(1, 2), R(0, 2) - R(2, 0), R(1, 0) - R(0, 1));
  if (th < 1e-6) return 0.5 * v;
  if (M_PI - th < 1e-4) {  // near pi: the axis from the diagonal of (R + I) / 2
    const Mat3 B = 0.5 * (R + Mat3::Identity());
    Vec3 axis;
    for (int i = 0; i < 3; ++i) axis[i] = std::sqrt(std::max(B(i, i), 0.0));
    int k = 0;
    for (int i = 1; i < 3; ++i)
      if (axis[i] > axis[k]) k = i;
    if (!(axis[k] > 0)) axis[k] = 1.0;
    for (int i = 0; i < 3; ++i)
      if (i != k && B(k, i) != 0) axis[i] = std::copysign(axis[i], B(k, i));
    axis /= axis.norm();
    return th * axis;
  }
  return th / (2.0 * std::sin(th)) * v;
}

Mat3 skew(const Vec3& v) {
  Mat3 S;
  S << 0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0;
  return S;
}

// --- law --------------------------------------------------------------------------------------

Vec6 motion_command(const Vec3& p, const Mat3& R, const Vec3& v, const Vec3& w, const Reference& ref, const Gains& g,
                    int m, const Vec3& e_ori) {
  (void)R;
  Vec6 f = Vec6::Zero();
  f.head<3>() = ref.a - g.kp_pos * (p - ref.p) - g.kv_pos * (v - ref.v);
  if (m == 3) return f;
  f.tail<3>() = ref.dw - g.kp_ori * e_ori - g.kv_ori * (w - ref.w);
  return f;
}

namespace {

template <int M>
VecN unified(const Eigen::Matrix<double, M, Eigen::Dynamic, 0, M, kMaxJoints>& J, const Eigen::Matrix<double, M, M>& Lam,
             const MatN& A, const MatNP& B, const MatN& C, const VecN& g, const VecN& qd,
             const Eigen::Matrix<double, M, 1>& xdot, const Eigen::Matrix<double, M, 1>& f_m, const Gains& gains,
             const TaskMatrices& tm, const Vec6* f_a, const VecN* posture, const MatN& A_inv, const VecP& qq,
             const VecN& q2, const Vec6* xdot_f) {
  using VecM = Eigen::Matrix<double, M, 1>;
  const VecN b_tilde = B * qq + C * q2;
  VecM inner;
  if (tm.motion_only) {
    inner = f_m + gains.kvq * xdot;
  } else {
    // the 3-D task (eq. 25) takes the translational block: force along n, position across it
    const VecM v_f = xdot_f ? VecM(xdot - xdot_f->template head<M>()) : xdot;
    const auto om = tm.omega.template topLeftCorner<M, M>();
    const auto omt = tm.omega_tilde.template topLeftCorner<M, M>();
    inner = om * f_m - gains.kvf * (omt * v_f) + gains.kvq * xdot;
  }
  VecM F = Lam * inner;
  if (f_a && !tm.motion_only) F = F + tm.omega_tilde.template topLeftCorner<M, M>() * f_a->template head<M>();
  VecN tau = J.transpose() * F - gains.kvq * (A * qd) + b_tilde + g;
  if (posture) {
    const Eigen::Matrix<double, Eigen::Dynamic, M, 0, kMaxJoints, M> Jbar = A_inv * J.transpose() * Lam;
    const int n = static_cast<int>(qd.size());
    const MatN N_T = MatN::Identity(n, n) - J.transpose() * Jbar.transpose();
    tau = tau + N_T * (A * (*posture));
  }
  return tau;
}

}  // namespace

VecN unified_torque(const Eigen::Ref<const Eigen::MatrixXd>& J, const Eigen::Ref<const Eigen::MatrixXd>& Lam,
                    const MatN& A, const MatNP& B, const MatN& C, const VecN& g, const VecN& qd,
                    const Eigen::Ref<const Eigen::VectorXd>& xdot, const Eigen::Ref<const Eigen::VectorXd>& f_m,
                    const Gains& gains, const TaskMatrices& tm, const Vec6* f_a, const VecN* posture,
                    const MatN& A_inv, const VecP& qq, const VecN& q2, const Vec6* xdot_f) {
  if (J.rows() == 6)
    return unified<6>(Mat6N(J), Mat6(Lam), A, B, C, g, qd, Vec6(xdot), Vec6(f_m), gains, tm, f_a, posture, A_inv, qq,
                      q2, xdot_f);
  return unified<3>(Mat3N(J), Mat3(Lam), A, B, C, g, qd, Vec3(xdot.head<3>()), Vec3(f_m.head<3>()), gains, tm, f_a,
                    posture, A_inv, qq, q2, xdot_f);
}

void PayloadEstimator::reset() { *this = PayloadEstimator(); }

void PayloadEstimator::add(const Vec6& w, const Mat3& R_WS, const Vec3& g_W) {
  const Vec3 g = R_WS.transpose() * g_W;
  Eigen::Matrix<double, 6, 10> H = Eigen::Matrix<double, 6, 10>::Zero();
  H.block<3, 1>(0, 0) = g;
  H.block<3, 3>(3, 1) = -skew(g);
  H.block<6, 6>(0, 4).setIdentity();
  HtH_.noalias() += H.transpose() * H;
  Htw_.noalias() += H.transpose() * w;
  wtw_ += w.squaredNorm();
  ++samples_;
}

PayloadEstimate PayloadEstimator::solve() const {
  PayloadEstimate e;
  e.samples = samples_;
  if (samples_ == 0) return e;
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 10, 10>> eig(HtH_);
  const auto& ev = eig.eigenvalues();
  e.condition = ev[0] > 0 ? ev[9] / ev[0] : INFINITY;
  const Eigen::Matrix<double, 10, 1> x = HtH_.ldlt().solve(Htw_);
  e.mass_kg = x[0];
  e.com_S = x[0] != 0 ? Vec3(x.segment<3>(1) / x[0]) : Vec3::Zero();
  e.offset = x.tail<6>();
  const double rss = wtw_ - 2.0 * x.dot(Htw_) + x.dot(HtH_ * x);
  e.residual_rms = std::sqrt(std::max(rss, 0.0) / (6.0 * samples_));
  return e;
}

Vec6 payload_wrench_S(double mass_kg, const Vec3& com_S, const Mat3& R_WS, const Vec3& g_W) {
  const Vec3 f = mass_kg * (R_WS.transpose() * g_W);
  Vec6 w;
  w << f, com_S.cross(f);
  return w;
}

VecN NullSpaceTask::acceleration(const VecN& q, const VecN& grad_log_w6) const {
  const int n = static_cast<int>(q.size());
  VecN a = VecN::Zero(n);
  if (has_posture) a += kp_posture * (q_posture - q);
  if (kp_limits > 0)
    for (int i = 0; i < n; ++i) {
      if (q[i] < q_lo[i]) a[i] += kp_limits * (q_lo[i] - q[i]);
      else if (q[i] > q_hi[i]) a[i] += kp_limits * (q_hi[i] - q[i]);
    }
  if (kp_singularity > 0) a += kp_singularity * grad_log_w6;
  return a.cwiseMax(-max_accel).cwiseMin(max_accel);
}

void LawTerms::form(const Coefficients& c) {
  K6 = c.J6.transpose() * c.Lambda6;
  const Mat3N J3 = c.J6.topRows<3>();
  K3 = J3.transpose() * c.Lambda3;
  qd_per_xd6 = c.A_inv * c.J6.transpose() * c.Lambda6;
  qd_per_xd3 = c.A_inv * J3.transpose() * c.Lambda3;
}

VecN motion_torque(const LawTerms& t, const Coefficients& c, int m, const VecN& qd,
                   const Eigen::Ref<const Eigen::VectorXd>& xdot, const Eigen::Ref<const Eigen::VectorXd>& f_m,
                   double kvq, const VecP& qq, const VecN& q2) {
  if (m == 6) {
    const Vec6 inner = Vec6(f_m) + kvq * Vec6(xdot);
    return t.K6 * inner - kvq * (c.A * qd) + c.B6 * qq + c.C6 * q2 + c.g;
  }
  const Vec3 inner = Vec3(f_m.head<3>()) + kvq * Vec3(xdot.head<3>());
  return t.K3 * inner - kvq * (c.A * qd) + c.B3 * qq + c.C3 * q2 + c.g;
}

VecN joint_computed_torque(const Coefficients& c, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d,
                           const VecN& qdd_d, const Gains& g) {
  VecP qq;
  VecN q2;
  qd_products(qd, qq, q2);
  const VecN acc = qdd_d + g.kp_joint * (q_d - q) + g.kv_joint * (qd_d - qd);
  return c.A * acc + c.Bj * qq + c.Cj * q2 + c.g;
}

VecN joint_pd_gravity(const VecN& g, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d, const VecN& kp,
                      const VecN& kd) {
  return g + kp.cwiseProduct(q_d - q) + kd.cwiseProduct(qd_d - qd);
}

VecN FrictionModel::torque(const VecN& qd) const {
  VecN out(qd.size());
  for (int j = 0; j < qd.size(); ++j) {
    const double s = std::tanh(qd[j] / v_eps);
    out[j] = viscous[j] * qd[j] + (s >= 0.0 ? coulomb_pos[j] : coulomb_neg[j]) * s;
  }
  return out;
}

bool saturate(VecN& tau, const VecN& limit) {
  bool sat = false;
  for (int j = 0; j < tau.size(); ++j) {
    const double t = tau[j];
    double o = std::max(t, -limit[j]);
    o = std::min(o, limit[j]);
    if (std::isnan(t)) o = t;
    sat = sat || (o != t) || std::isnan(t);
    tau[j] = o;
  }
  return sat;
}

// --- estimator --------------------------------------------------------------------------------
//
// A second-order tracking observer per joint, driven by the model's acceleration:
//   x_pred = x + dt v + dt^2 a / 2 ; v_pred = v + dt a ; e = q_meas - x_pred
//   x = x_pred + alpha e ; v = v_pred + (beta / dt) e,   alpha = 2 w dt, beta = (w dt)^2 (clamped)
// A missing frame leaves the joint predicting; its next velocity correction is capped at the gain
// the loop has for the whole time since its last sample. A frame after the feedback deadline is
// applied to the state at its own SYNC before the next prediction.

JointObserver::JointObserver(int n, double dt, double bandwidth_hz)
    : x(VecN::Zero(n)), v(VecN::Zero(n)), since_s(VecN::Zero(n)), error_rad(VecN::Zero(n)),
      error_over_s(VecN::Constant(n, dt)), error_over(dt), w_(2 * M_PI * bandwidth_hz), dt_(dt), last_dt_(dt) {}

void JointObserver::gains(double dt, double& alpha, double& beta) const {
  const double wdt = w_ * dt;
  alpha = std::min(0.95, 2.0 * wdt);
  beta = std::min(0.9, wdt * wdt);
}

VecN JointObserver::velocity_gain(double one_step, const VecN& T) const {
  VecN out(T.size());
  for (int j = 0; j < T.size(); ++j)
    out[j] = std::min(one_step, std::min(0.9 / std::max(T[j], 1e-12), w_ * w_ * T[j]));
  return out;
}

void JointObserver::correct_late(const VecN* late_q, const BoolN* late_valid) {
  if (!late_q || !late_valid) return;
  const int n = static_cast<int>(x.size());
  if (!initialised) {
    if (late_valid->all()) {
      x = *late_q;
      initialised = true;
      since_s.setZero();
      fresh_ = true;
    }
    return;
  }
  bool any = false;
  BoolN use(n);
  for (int j = 0; j < n; ++j) {
    use[j] = (*late_valid)[j] && since_s[j] > 0.0;
    any = any || use[j];
  }
  if (!any) return;
  const double dt = last_dt_;
  double alpha, beta;
  gains(dt, alpha, beta);
  VecN e(n);
  for (int j = 0; j < n; ++j) e[j] = use[j] ? (*late_q)[j] - x[j] : 0.0;
  late_errors.push_back(LateError{e, since_s});
  x = x + alpha * e;
  v = v + velocity_gain(beta / dt, since_s).cwiseProduct(e);
  bool still = false;
  for (int j = 0; j < n; ++j) {
    if (use[j]) since_s[j] = 0.0;
    still = still || since_s[j] != 0.0;
  }
  fresh_ = !still;
}

void JointObserver::predict(const VecN* accel, double dt, VecN& x_out, VecN& v_out) const {
  if (!initialised) {
    x_out = x;
    v_out = v;
    return;
  }
  if (accel) {
    x_out = x + dt * v + (0.5 * dt * dt) * (*accel);
    v_out = v + dt * (*accel);
  } else {
    x_out = x + dt * v;
    v_out = v;
  }
}

void JointObserver::update(const VecN& q_meas_in, const BoolN& valid_in, const VecN* accel, double dt,
                           const VecN* late_q, const BoolN* late_valid, VecN& q_out, VecN& qd_out) {
  const int n = static_cast<int>(x.size());
  if (!initialised) {
    // from a whole sample, at rest; a joint whose frame came after the last deadline counts with it
    VecN q_meas = q_meas_in;
    BoolN valid = valid_in;
    if (late_q && late_valid) {
      for (int j = 0; j < n; ++j) {
        if (!valid[j]) q_meas[j] = (*late_q)[j];
        valid[j] = valid[j] || (*late_valid)[j];
      }
    }
    x = q_meas;
    initialised = valid.all();
    q_out = x;
    qd_out = v;
    return;
  }
  correct_late(late_q, late_valid);
  double alpha, beta;
  gains(dt, alpha, beta);
  VecN x_pred, v_pred;
  predict(accel, dt, x_pred, v_pred);
  const bool whole = valid_in.all();
  VecN e(n);
  for (int j = 0; j < n; ++j) e[j] = (whole || valid_in[j]) ? q_meas_in[j] - x_pred[j] : 0.0;
  error_rad = e;
  x = x_pred + alpha * e;
  VecN since(n);
  if (fresh_) {
    v = v_pred + (beta / dt) * e;
    for (int j = 0; j < n; ++j) since[j] = valid_in[j] ? 0.0 : dt;
    error_over_scalar = true;
    error_over = dt;
    error_over_s.setConstant(n, dt);
  } else {
    const VecN T = since_s + VecN::Constant(n, dt);
    v = v_pred + velocity_gain(beta / dt, T).cwiseProduct(e);
    for (int j = 0; j < n; ++j) since[j] = valid_in[j] ? 0.0 : T[j];
    error_over_scalar = false;
    error_over_s = T;
  }
  if (whole) {
    if (!fresh_) {
      since_s.setZero();
      fresh_ = true;
    }
  } else {
    since_s = since;
    fresh_ = !(since.array() != 0.0).any();
  }
  last_dt_ = dt;
  q_out.resize(n);
  for (int j = 0; j < n; ++j) q_out[j] = (whole || valid_in[j]) ? q_meas_in[j] : x_pred[j];
  qd_out = v;
}

VecN model_acceleration(const Coefficients& c, const VecN& tau_acting, const VecN& qd, const VecN& tau_friction,
                        const BoolN& driven) {
  const int n = static_cast<int>(qd.size());
  if (!driven.any()) return VecN::Zero(n);
  VecP qq;
  VecN q2;
  qd_products(qd, qq, q2);
  const VecN rhs = tau_acting - c.Bj * qq - c.Cj * q2 - c.g - tau_friction;
  VecN a = c.A_inv * rhs;
  if (!driven.all())
    for (int j = 0; j < n; ++j)
      if (!driven[j]) a[j] = 0.0;
  return a;
}

void OperationalEstimator::expand(const VecN& q, Vec3& p, Mat3& R, Mat6N* J_out) const {
  const VecN dq = q - c->q;
  Vec6 dx;
  if (second_order && c->has_derivatives) {
    const int n = static_cast<int>(q.size());
    Mat6N dJ = Mat6N::Zero(6, n);
    for (int i = 0; i < n; ++i) dJ += dq[i] * c->dJ[i];  // sum_i dJ_i dq_i
    dx = c->J6 * dq + 0.5 * (dJ * dq);
    if (J_out) *J_out = c->J6 + dJ;
  } else {
    dx = c->J6 * dq;
    if (J_out) *J_out = c->J6;
  }
  p = c->p_WE + dx.head<3>();
  R = exp_so3(dx.tail<3>()) * c->R_WE;
}

void OperationalEstimator::pose(const VecN& q, Vec3& p, Mat3& R) { expand(q, p, R, &J); }
void OperationalEstimator::pose_of(const VecN& q, Vec3& p, Mat3& R) const { expand(q, p, R, nullptr); }

void OperationalEstimator::twist(const VecN& qd, Vec3& v, Vec3& w) const {
  const Vec6 xd = J * qd;
  v = xd.head<3>();
  w = xd.tail<3>();
}

// --- force ------------------------------------------------------------------------------------

TaskMatrices force_task_matrices(const Vec3& n, bool align, bool comply, const Vec3* free_axis) {
  const Mat3 nn = n * n.transpose();
  TaskMatrices tm;
  tm.motion_only = false;
  tm.omega.setIdentity();
  tm.omega.topLeftCorner<3, 3>() -= nn;
  tm.omega_tilde.setZero();
  tm.omega_tilde.topLeftCorner<3, 3>() = nn;
  if (comply) {
    tm.omega.topLeftCorner<3, 3>().setZero();
    tm.omega_tilde.topLeftCorner<3, 3>().setIdentity();
  } else if (free_axis) {
    const Mat3 aa = *free_axis * free_axis->transpose();
    tm.omega.topLeftCorner<3, 3>() -= aa;
    tm.omega_tilde.topLeftCorner<3, 3>() += aa;
  }
  if (align) {
    tm.omega.bottomRightCorner<3, 3>() = nn;
    tm.omega_tilde.bottomRightCorner<3, 3>() = Mat3::Identity() - nn;
  }
  return tm;
}

Vec3 applied_moment_W(const Vec6& wrench_S, const Mat3& R_WS, const Vec3& r_TS_W) {
  const Vec3 f = R_WS * wrench_S.head<3>();
  return -(R_WS * wrench_S.tail<3>() + skew(r_TS_W) * f);
}

namespace {

double smoothstep(double u) {
  u = std::min(1.0, std::max(0.0, u));
  return u * u * (3.0 - 2.0 * u);
}

Vec3 at_most(const Vec3& v, double limit) {
  const double norm = v.norm();
  return norm > limit ? Vec3(v * (limit / norm)) : v;
}

}  // namespace

ForceControl::ForceControl(const ForceSpec& s, const ForceGains& g) : spec(s), gains(g) { set_matrices(s); }

void ForceControl::set_matrices(const ForceSpec& s) {
  const Vec3* axis = s.has_free_axis ? &s.free_axis : nullptr;
  free_ = force_task_matrices(s.n, false, false);
  contact_ = (s.align || s.complies()) ? force_task_matrices(s.n, s.align, s.comply, axis) : free_;
  reapproach_ = s.complies() ? force_task_matrices(s.n, false, s.comply, axis) : free_;
}

const TaskMatrices& ForceControl::tm() const {
  if (phase != APPROACH) return contact_;
  return engaged ? reapproach_ : free_;
}

void ForceControl::retarget(const ForceSpec& s) {
  if (phase != APPROACH && (s.f_d_W - spec.f_d_W).norm() > 1e-9) {
    f_contact = reference();
    phase = RAMP;
    t_phase = 0.0;
  }
  if (s.align != spec.align) integral_m.setZero();
  if (s.align != spec.align || s.comply != spec.comply || s.has_free_axis != spec.has_free_axis ||
      s.free_axis != spec.free_axis)
    set_matrices(s);
  spec = s;
}

void ForceControl::ramp_from_measured() {
  if (phase != APPROACH) {
    phase = RAMP;
    t_phase = 0.0;
    ramp_from_next_ = true;
  }
}

double ForceControl::reference() const {
  const double f_d = spec.f_d_W.norm();
  if (phase == APPROACH) return 0.0;
  if (phase == RAMP) {
    const double s = spec.ramp_s > 0 ? smoothstep(t_phase / spec.ramp_s) : 1.0;
    return f_contact + s * (f_d - f_contact);
  }
  return f_d;
}

ForceCommand ForceControl::step(const Vec3& f_applied_W, const Vec3& p_W, double dt, const Vec3* m_applied_W) {
  const ForceGains& g = gains;
  if (spec.align && !m_applied_W) throw std::invalid_argument("an aligning force task needs the applied moment");
  const Vec3 n = spec.n;
  const double f_n = f_applied_W.dot(n);
  t_phase += dt;
  if (phase == APPROACH) {
    const double along = p_W.dot(n);
    if (!has_approach_from) {
      approach_from = along;
      has_approach_from = true;
    }
    if (f_n >= spec.contact_N) {
      phase = RAMP;
      t_phase = 0.0;
      f_contact = f_n;
      integral = 0.0;
      below_s = 0.0;
      integral_m.setZero();
      ++contacts_made;
      engaged = true;
      has_approach_from = false;
    } else if (along - approach_from > spec.approach_limit_m) {
      no_contact = true;
    }
  } else {
    if (ramp_from_next_) {
      f_contact = f_n;
      ramp_from_next_ = false;
    }
    below_s = f_n < 0.5 * spec.contact_N ? below_s + dt : 0.0;
    if (below_s >= g.loss_s) {
      phase = APPROACH;
      t_phase = 0.0;
      integral = 0.0;
      ++contacts_lost;
    } else if (phase == RAMP && t_phase >= spec.ramp_s) {
      phase = REGULATE;
      t_phase = 0.0;
    }
  }
  ForceCommand cmd;
  double f_ref;
  if (phase == APPROACH || below_s > 0.0) {
    // approaching - or the force has just vanished: a guarded move at once, never the force law
    // pushing into nothing for loss_s
    f_ref = phase == APPROACH ? 0.0 : reference();
    cmd.xdot_f.head<3>() = spec.approach_speed_m_s * n;
  } else {
    f_ref = reference();
    const double err = f_ref - f_n;
    if (g.kif > 0.0 && phase == REGULATE) {
      const double lim = g.integral_limit_N / g.kif;
      integral = std::min(lim, std::max(-lim, integral + err * dt));
    }
    cmd.f_a.head<3>() = (f_ref + g.kpf * err + g.kif * integral) * n;
    if (spec.align) {  // the moments across n to m_d: M_a* = m_d - kpm e - kim integral(e), e = m_t - m_d
      const Vec3& m = *m_applied_W;
      const Vec3 e = (m - m.dot(n) * n) - spec.m_d_W;
      if (g.kim > 0.0 && phase == REGULATE) {
        const double lim = g.integral_limit_Nm / g.kim;
        integral_m = (integral_m + e * dt).cwiseMax(-lim).cwiseMin(lim);
      }
      cmd.f_a.tail<3>() = spec.m_d_W - g.kpm * e - g.kim * integral_m;
      cmd.xdot_f.tail<3>() = at_most(-g.kam * e, g.max_align_speed_rad_s);
    }
  }
  if (spec.complies() && engaged) {  // the free translations: zero force, a velocity reference towards it
    const Vec3 f_t = spec.comply ? Vec3(f_applied_W - f_n * n) : Vec3(f_applied_W.dot(spec.free_axis) * spec.free_axis);
    cmd.f_a.head<3>() -= g.kpf * f_t;
    cmd.xdot_f.head<3>() += at_most(-g.kac * f_t, g.max_comply_speed_m_s);
  }
  cmd.f_ref_W = f_ref * n;
  cmd.phase = phase;
  return cmd;
}

// --- references -------------------------------------------------------------------------------

void min_jerk(double tau, double& s, double& ds, double& dds) {
  const double t = std::min(1.0, std::max(0.0, tau));
  s = std::pow(t, 3) * (10 - 15 * t + 6 * t * t);
  ds = 30 * t * t * std::pow(1 - t, 2);
  dds = 60 * t * (1 - t) * (1 - 2 * t);
}

double Trapezoid::duration() const {
  return v > 0 ? t_ramp + std::max(0.0, distance - v * t_ramp) / v + t_ramp : 0.0;
}

void Trapezoid::operator()(double t, double& s, double& ds, double& dds) const {
  if (v <= 0) {
    s = ds = dds = 0.0;
    return;
  }
  const double T = duration(), Tr = t_ramp;
  t = std::min(std::max(t, 0.0), T);
  if (t < Tr) {
    const double u = t / Tr;
    s = v * Tr * (std::pow(u, 3) - std::pow(u, 4) / 2);
    ds = v * (3 * u * u - 2 * std::pow(u, 3));
    dds = v / Tr * (6 * u - 6 * u * u);
    return;
  }
  if (t > T - Tr) {
    double s_end, d1, d2;
    (*this)(T - Tr, s_end, d1, d2);
    const double u = (t - (T - Tr)) / Tr;
    s = s_end + v * Tr * (u - (std::pow(u, 3) - std::pow(u, 4) / 2));
    ds = v * (1 - (3 * u * u - 2 * std::pow(u, 3)));
    dds = -v / Tr * (6 * u - 6 * u * u);
    return;
  }
  s = v * Tr / 2 + v * (t - Tr);
  ds = v;
  dds = 0.0;
}

const char* kind_name(Segment::Kind k) {
  static const char* names[] = {"hold", "goto", "line", "circle", "joint_goto", "force", "identify_payload"};
  return names[k];
}

void Segment::identify_phase(double t, int& pose, double& u, bool& measuring) const {
  u = -1.0;
  if (t < dwell_s) {
    pose = 0;
    measuring = t >= dwell_s - measure_s;
    return;
  }
  const double step = move_s + dwell_s;
  pose = std::min(static_cast<int>(std::floor((t - dwell_s) / step)) + 1, static_cast<int>(poses.size()) - 1);
  const double into = t - dwell_s - (pose - 1) * step;
  if (into < move_s) u = into / move_s;
  measuring = into >= move_s + dwell_s - measure_s;
}

Reference Segment::reference(double t) const {
  const double motion_T = duration - settle_s;
  Reference r;
  if (kind == HOLD || motion_T <= 0) return still(p1, R1);
  if (kind == IDENTIFY_PAYLOAD) {
    int k;
    double u;
    bool measuring;
    identify_phase(t, k, u, measuring);
    if (u < 0) return still(p0, poses[k]);
    double s, ds, dds;
    min_jerk(u, s, ds, dds);
    const Vec3 rot = log_so3(poses[k] * poses[k - 1].transpose());
    r.p = p0;
    r.R = exp_so3(s * rot) * poses[k - 1];
    r.w = ds / move_s * rot;
    r.dw = dds / std::pow(move_s, 2) * rot;
    return r;
  }
  if (kind == CIRCLE) {
    double th, dth, ddth;
    profile(t, th, dth, ddth);
    const Vec3 radial = std::cos(th) * circle_u + std::sin(th) * circle_v;
    const Vec3 tangent = -std::sin(th) * circle_u + std::cos(th) * circle_v;
    r.p = circle_center - circle_r * radial;
    r.v = -circle_r * dth * tangent;
    r.a = -circle_r * ddth * tangent + circle_r * dth * dth * radial;
    r.R = R0;
    return r;
  }
  if (kind == LINE || (kind == FORCE && has_profile)) {
    double s, ds, dds;
    profile(t, s, ds, dds);
    const Vec3 d = p1 - p0;
    const double L = d.norm();
    const Vec3 u = L > 0 ? Vec3(d / L) : Vec3::Zero();
    r.p = p0 + s * u;
    r.v = ds * u;
    r.a = dds * u;
    r.R = R0;
    return r;
  }
  if (kind == FORCE) return still(p1, R1);
  double s, ds, dds;  // goto: min-jerk on position and orientation
  min_jerk(t / motion_T, s, ds, dds);
  ds = ds / motion_T;
  dds = dds / std::pow(motion_T, 2);
  const Vec3 d = p1 - p0;
  const Vec3 rot = log_so3(R1 * R0.transpose());
  r.p = p0 + s * d;
  r.v = ds * d;
  r.a = dds * d;
  r.R = exp_so3(s * rot) * R0;
  r.w = ds * rot;
  r.dw = dds * rot;
  return r;
}

void Segment::joint_reference(double t, VecN& q, VecN& qd, VecN& qdd) const {
  if (kind == JOINT_GOTO) {
    const double T = duration - settle_s;
    double s, ds, dds;
    min_jerk(T > 0 ? t / T : 1.0, s, ds, dds);
    const VecN d = q1 - q0;
    q = q0 + s * d;
    qd = T > 0 ? VecN((ds / T) * d) : VecN(0 * d);
    qdd = T > 0 ? VecN((dds / std::pow(T, 2)) * d) : VecN(0 * d);
    return;
  }
  const int K = static_cast<int>(plan_t.size());
  int i = static_cast<int>(std::lower_bound(plan_t.begin(), plan_t.end(), t) - plan_t.begin()) - 1;
  i = std::min(std::max(i, 0), K - 2);
  double a = (t - plan_t[i]) / (plan_t[i + 1] - plan_t[i]);
  a = std::min(std::max(a, 0.0), 1.0);
  q = plan_q[i] + a * (plan_q[i + 1] - plan_q[i]);
  qd = plan_qd[i] + a * (plan_qd[i + 1] - plan_qd[i]);
  qdd = VecN::Zero(plan_q[i].size());
}

// --- the sequence -----------------------------------------------------------------------------

void TaskSequence::reset(const Reference* hold, std::vector<Segment> segs) {
  segments = std::move(segs);
  index = 0;
  t_s = 0.0;
  has_final = hold != nullptr;
  if (hold) final_ref = *hold;
  p_shift.setZero();
  R_shift.setIdentity();
  shifting_ = complied_ = false;
}

const Segment* TaskSequence::expired() const {
  const Segment* seg = current();
  return seg && t_s >= seg->duration ? seg : nullptr;
}

double TaskSequence::tick(double dt_s) {
  const double t = t_s;
  t_s += dt_s;
  return t;
}

void TaskSequence::advance() {
  const Segment& seg = segments[index];
  final_ref = shifted(seg.reference(seg.duration));
  has_final = true;
  ++index;
  t_s -= seg.duration;
}

void TaskSequence::add(const Segment& seg, bool replace) {
  if (replace && index + 1 < static_cast<int>(segments.size())) segments.erase(segments.begin() + index + 1, segments.end());
  segments.push_back(seg);
}

Reference TaskSequence::shifted(const Reference& ref) const {
  if (!shifting_) return ref;
  Reference r = ref;
  r.p = ref.p + p_shift;
  r.R = R_shift * ref.R;
  r.w = R_shift * ref.w;
  r.dw = R_shift * ref.dw;
  return r;
}

void TaskSequence::absolute() {
  p_shift.setZero();
  R_shift.setIdentity();
  shifting_ = false;
}

void TaskSequence::leave_force(const Segment& seg, const Vec3& p) {
  // where the force left the tool along n, and across it where the task complied
  const Vec3 n = seg.force.n;
  const Vec3 off = p - (seg.p1 + p_shift);
  Vec3 left = off.dot(n) * n;
  if (complied_ && seg.force.has_free_axis) left += off.dot(seg.force.free_axis) * seg.force.free_axis;
  p_shift = p_shift + (complied_ && seg.force.comply ? off : left);
  shifting_ = true;
  complied_ = false;
}

void TaskSequence::keep_alignment(const Segment& seg, const Mat3& R) {
  R_shift = R * seg.R1.transpose();
  shifting_ = true;
}

bool TaskSequence::live_start(int& last, Vec3& p, Mat3& R) const {
  if (pending()) {
    last = static_cast<int>(segments.size()) - 1;
    p = segments.back().p1;
    R = segments.back().R1;
    return true;
  }
  last = -1;
  p = final_ref.p - p_shift;
  R = R_shift.transpose() * final_ref.R;
  return false;
}

}  // namespace opspace::servo
