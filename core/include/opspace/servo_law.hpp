// The servo level's pure parts (no I/O): the control laws, the state estimation, active force
// control, the task references and the task sequence. Their Python originals remain as the test
// oracle (tests/oracles/servo, and controller/servo/tasks.py's Segment for the references):
//
//   law        eq. 9, 20, 32-34 (motion and force, unified; the redundant 3-D form, eq. 25-26),
//              joint-space laws, friction feedforward, saturation, SO(3) errors
//   estimator  the joint observer (late samples, capped velocity gain) and the operational
//              position estimator of sec. 3 (first or second order)
//   force      the force-controlled direction of sec. 4 (approach, ramp, regulate; align, comply)
//   reference  each segment kind's reference at a time (min-jerk, smooth trapezoid, circle, ...)
//   sequence   which segment runs, its clock, the shift of the references force tasks leave
#pragma once

#include <string>
#include <vector>

#include "opspace/model.hpp"
#include "opspace/types.hpp"

namespace opspace::servo {

// --- SO(3) ------------------------------------------------------------------------------------

Mat3 exp_so3(const Vec3& w);
Vec3 log_so3(const Mat3& R);
inline Vec3 orientation_error(const Mat3& R, const Mat3& R_d) { return log_so3(R * R_d.transpose()); }
Mat3 skew(const Vec3& v);

// --- law --------------------------------------------------------------------------------------

struct Gains {
  double kp_pos = 900, kv_pos = 60, kp_ori = 900, kv_ori = 60, kvq = 20;
  double kvf = 60, kpf = 3, kif = 20, kpm = 3, kim = 20, kam = 0.5, kac = 0.005;
  double kp_joint = 400, kv_joint = 40;
  double ki_pos = 0, ki_ori = 0;  // the operational-space integral term (0: none)
};

struct Reference {
  Vec3 p = Vec3::Zero(), v = Vec3::Zero(), a = Vec3::Zero();
  Mat3 R = Mat3::Identity();
  Vec3 w = Vec3::Zero(), dw = Vec3::Zero();
};

inline Reference still(const Vec3& p, const Mat3& R) {
  Reference r;
  r.p = p;
  r.R = R;
  return r;
}

// Omega (eq. 15) and Omega~ (eq. 18)
struct TaskMatrices {
  Mat6 omega = Mat6::Identity(), omega_tilde = Mat6::Zero();
  bool motion_only = true;
};

// F*_m of eq. 33 (without its kvq term) for a 6-D (m = 6) or position (m = 3) task
Vec6 motion_command(const Vec3& p, const Mat3& R, const Vec3& v, const Vec3& w, const Reference& ref,
                    const Gains& g, int m, const Vec3& e_ori);

// eq. 32 (eq. 20 when J is square) with Omega / Omega~, the active force F_a*, the velocity xdot_f
// that F_s* damps towards, an optional posture acceleration (N^T A posture, eq. 24)
VecN unified_torque(const Eigen::Ref<const Eigen::MatrixXd>& J, const Eigen::Ref<const Eigen::MatrixXd>& Lam,
                    const MatN& A, const MatNP& B, const MatN& C, const VecN& g, const VecN& qd,
                    const Eigen::Ref<const Eigen::VectorXd>& xdot, const Eigen::Ref<const Eigen::VectorXd>& f_m,
                    const Gains& gains, const TaskMatrices& tm, const Vec6* f_a, const VecN* posture,
                    const MatN& A_inv, const VecP& qq, const VecN& q2, const Vec6* xdot_f);

// what the motion law forms from one coefficient set alone: K = J^T Lambda for both task forms,
// and the joint velocity a task velocity asks for (A^-1 J^T Lambda)
struct LawTerms {
  MatN6 K6, qd_per_xd6;
  MatN3 K3, qd_per_xd3;
  void form(const Coefficients& c);
};

// eq. 32 with Omega = I, the per-cycle form: K (F*_m + kvq xdot) - kvq A qd + B~[qd qd] + C~[qd^2] + g
VecN motion_torque(const LawTerms& t, const Coefficients& c, int m, const VecN& qd,
                   const Eigen::Ref<const Eigen::VectorXd>& xdot, const Eigen::Ref<const Eigen::VectorXd>& f_m,
                   double kvq, const VecP& qq, const VecN& q2);

VecN joint_computed_torque(const Coefficients& c, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d,
                           const VecN& qdd_d, const Gains& g);
VecN joint_pd_gravity(const VecN& g, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d,
                      const VecN& kp, const VecN& kd);

struct FrictionModel {
  VecN viscous, coulomb_pos, coulomb_neg;  // link side; negative magnitudes
  double v_eps = 0.01;
  VecN torque(const VecN& qd) const;  // what cancels the modelled friction at qd
};

// clip to the drives' peak torque; true if a joint was clipped
bool saturate(VecN& tau, const VecN& limit);

// eq. 24's null-space task: Gamma_0 = A a_0, applied as N^T Gamma_0 (unified_torque's posture),
// with a_0 a joint acceleration of three terms, each optional (a gain of 0 leaves it out):
//   posture       kp_posture (q_posture - q)
//   joint limits  kp_limits (q_lo - q) below q_lo, kp_limits (q_hi - q) above q_hi (q_lo, q_hi: the
//                 joint limits moved inwards by the task's margin): a one-sided spring at each end
//   singularity   kp_singularity d log w6 / dq (the manipulability gradient of the coefficient set)
// and |a_0| at most max_accel per joint (the singularity term grows as the arm nears one)
struct NullSpaceTask {
  bool active = false;
  bool has_posture = false;
  VecN q_posture;
  double kp_posture = 0;
  VecN q_lo, q_hi;
  double kp_limits = 0;
  double kp_singularity = 0;
  double max_accel = 0;
  VecN acceleration(const VecN& q, const VecN& grad_log_w6) const;
};

// --- estimator --------------------------------------------------------------------------------

class JointObserver {
 public:
  JointObserver() = default;
  JointObserver(int n, double dt, double bandwidth_hz);
  VecN x, v;
  bool initialised = false;
  VecN since_s;  // per joint, time since its last sample applied (0: this state's own)
  VecN error_rad;
  VecN error_over_s;  // the interval each joint was predicted over (all equal when fresh)
  bool error_over_scalar = true;
  double error_over = 0.0;
  struct LateError {
    VecN error, over;
  };
  std::vector<LateError> late_errors;  // applied since the last take (usually none)

  void correct_late(const VecN* late_q, const BoolN* late_valid);
  void predict(const VecN* accel, double dt, VecN& x_out, VecN& v_out) const;
  void update(const VecN& q_meas, const BoolN& valid, const VecN* accel, double dt, const VecN* late_q,
              const BoolN* late_valid, VecN& q_out, VecN& qd_out);

 private:
  double w_ = 0.0, dt_ = 0.0, last_dt_ = 0.0;
  bool fresh_ = true;
  void gains(double dt, double& alpha, double& beta) const;
  VecN velocity_gain(double one_step, const VecN& T) const;
};

// A^-1 (tau - b(q, qd) - g - tau_friction) for the driven joints, 0 for the others
VecN model_acceleration(const Coefficients& c, const VecN& tau_acting, const VecN& qd, const VecN& tau_friction,
                        const BoolN& driven);

class OperationalEstimator {
 public:
  bool second_order = false;
  const Coefficients* c = nullptr;
  Mat6N J;  // the Jacobian at the last q given to pose()
  void set(const Coefficients* coeffs) {
    c = coeffs;
    J = c->J6;
  }
  void pose(const VecN& q, Vec3& p, Mat3& R);          // J becomes the Jacobian there
  void pose_of(const VecN& q, Vec3& p, Mat3& R) const;  // another configuration, J kept
  void twist(const VecN& qd, Vec3& v, Vec3& w) const;

 private:
  void expand(const VecN& q, Vec3& p, Mat3& R, Mat6N* J) const;
};

// --- force (sec. 4) ---------------------------------------------------------------------------

enum ForcePhase { NONE = 0, APPROACH = 1, RAMP = 2, REGULATE = 3 };

// A force task's selection (eq. 14-19) in the frame whose z is n = f_d / |f_d|: force along n;
// across it, position control, or free with zero force (comply: both axes; free_axis: that one);
// the rotations under position control, or (align) the moments about the two axes across n
// controlled to m_d_W (zero: the face turns flush), the rotation about n held
struct ForceSpec {
  Vec3 f_d_W = Vec3::Zero();
  double approach_speed_m_s = 0.02, ramp_s = 0.5, contact_N = 2.0, approach_limit_m = 0.05;
  bool align = false, comply = false;
  Vec3 n = Vec3::UnitZ();  // f_d / |f_d|
  bool has_free_axis = false;
  Vec3 free_axis = Vec3::Zero();  // unit, across n
  Vec3 m_d_W = Vec3::Zero();      // across n
  bool complies() const { return comply || has_free_axis; }
};

struct ForceGains {
  double kpf = 0, kif = 0, integral_limit_N = 0, loss_s = 0;
  double kpm = 0, kim = 0, integral_limit_Nm = 0, kam = 0, max_align_speed_rad_s = 0, kac = 0, max_comply_speed_m_s = 0;
};

TaskMatrices force_task_matrices(const Vec3& n, bool align, bool comply, const Vec3* free_axis = nullptr);

struct ForceCommand {
  Vec6 f_a = Vec6::Zero(), xdot_f = Vec6::Zero();
  Vec3 f_ref_W = Vec3::Zero();
  ForcePhase phase = NONE;
};

class ForceControl {
 public:
  ForceControl(const ForceSpec& spec, const ForceGains& gains);
  ForceSpec spec;
  ForceGains gains;
  bool engaged = false;
  ForcePhase phase = APPROACH;
  double t_phase = 0, f_contact = 0, integral = 0, below_s = 0;
  Vec3 integral_m = Vec3::Zero();
  int contacts_lost = 0, contacts_made = 0;
  bool has_approach_from = false;
  double approach_from = 0;
  bool no_contact = false;
  const TaskMatrices& tm() const;
  void retarget(const ForceSpec& s);
  void ramp_from_measured();
  double reference() const;
  ForceCommand step(const Vec3& f_applied_W, const Vec3& p_W, double dt, const Vec3* m_applied_W);

 private:
  TaskMatrices free_, contact_, reapproach_;
  bool ramp_from_next_ = false;
  void set_matrices(const ForceSpec& s);
};

inline Vec3 applied_force_W(const Vec6& wrench_S, const Mat3& R_WS) { return -(R_WS * wrench_S.head<3>()); }
Vec3 applied_moment_W(const Vec6& wrench_S, const Mat3& R_WS, const Vec3& r_TS_W);

// --- payload identification ----------------------------------------------------------------

// The static wrench a payload (mass m, centre of mass c_S in the sensor frame) puts on the wrist
// sensor, plus the sensor's offsets o (6), is linear in x = (m, m c_S, o):
//   w_S = [ g_S  0          I  0 ] x,   g_S = R_WS^T g_W
//         [ 0   -[g_S]x     0  I ]
// Samples in at least three orientations with gravity turning in the sensor's axes make it
// observable; add() accumulates the normal equations, solve() is their least squares.
struct PayloadEstimate {
  double mass_kg = 0;
  Vec3 com_S = Vec3::Zero();
  Vec6 offset = Vec6::Zero();
  double residual_rms = 0;  // of the wrench rows (N and N m together)
  double condition = 0;     // of the normal equations (large: the orientations did not turn gravity enough)
  int samples = 0;
};

class PayloadEstimator {
 public:
  void reset();
  void add(const Vec6& wrench_S, const Mat3& R_WS, const Vec3& g_W);
  int samples() const { return samples_; }
  PayloadEstimate solve() const;

 private:
  Eigen::Matrix<double, 10, 10> HtH_ = Eigen::Matrix<double, 10, 10>::Zero();
  Eigen::Matrix<double, 10, 1> Htw_ = Eigen::Matrix<double, 10, 1>::Zero();
  double wtw_ = 0;
  int samples_ = 0;
};

// the wrench a payload (mass, centre of mass in the sensor frame) puts on the sensor at R_WS
Vec6 payload_wrench_S(double mass_kg, const Vec3& com_S, const Mat3& R_WS, const Vec3& g_W);

// --- references -------------------------------------------------------------------------------

struct Trapezoid {  // distance D at cruise speed v, smoothstep speed ramps of t_ramp at both ends
  double distance = 0, v = 0, t_ramp = 0;
  double duration() const;
  void operator()(double t, double& s, double& ds, double& dds) const;
};

struct Segment {
  enum Kind { HOLD, GOTO, LINE, CIRCLE, JOINT_GOTO, FORCE, IDENTIFY_PAYLOAD };
  Kind kind = HOLD;
  int index = 0;
  int64_t uid = 0;  // unique in a run (a force segment's identity across cycles)
  std::string name;
  double duration = 0, settle_s = 0;
  Vec3 p0 = Vec3::Zero(), p1 = Vec3::Zero();
  Mat3 R0 = Mat3::Identity(), R1 = Mat3::Identity();
  VecN q0, q1;
  int m = 6;                // 3: the redundant position task
  bool joint_pd = false;    // the joint PD baseline controller
  bool has_kvq = false;
  double kvq = 0;
  bool has_perturb = false;
  VecN perturb_qd;
  bool has_profile = false;
  Trapezoid profile;
  Vec3 circle_center = Vec3::Zero(), circle_u = Vec3::Zero(), circle_v = Vec3::Zero();
  double circle_r = 0;
  std::vector<double> plan_t;  // the baseline's joint plan (t, q, qd)
  std::vector<VecN> plan_q, plan_qd;
  bool has_force = false;
  ForceSpec force;
  NullSpaceTask null_space;
  // identify_payload: the orientations visited (stay at the first dwell_s, then turn to each next
  // in move_s and stay dwell_s), the last measure_s of each stay measured
  std::vector<Mat3> poses;
  double move_s = 0, dwell_s = 0, measure_s = 0;
  // which pose, and the fraction of the turn to it (u < 0: staying; measuring: in the measured part)
  void identify_phase(double t, int& pose, double& u, bool& measuring) const;

  bool slides() const { return has_force && has_profile; }
  bool joint_space() const { return kind == JOINT_GOTO; }
  Reference reference(double t) const;
  void joint_reference(double t, VecN& q, VecN& qd, VecN& qdd) const;
};

void min_jerk(double tau, double& s, double& ds, double& dds);
const char* kind_name(Segment::Kind k);  // as TaskSpec.kind spells it

// --- the sequence -----------------------------------------------------------------------------

class TaskSequence {
 public:
  std::vector<Segment> segments;
  int index = 0;
  double t_s = 0;
  bool has_final = false;
  Reference final_ref;
  Vec3 p_shift = Vec3::Zero();
  Mat3 R_shift = Mat3::Identity();

  void reset(const Reference* hold, std::vector<Segment> segs);
  const Segment* current() const { return index < static_cast<int>(segments.size()) ? &segments[index] : nullptr; }
  const Segment* following() const {
    return index + 1 < static_cast<int>(segments.size()) ? &segments[index + 1] : nullptr;
  }
  bool pending() const { return index < static_cast<int>(segments.size()); }
  const Segment* expired() const;
  void restart() { index = 0, t_s = 0.0; }
  double tick(double dt_s);
  void advance();
  void add(const Segment& seg, bool replace);
  Reference shifted(const Reference& ref) const;
  void absolute();
  void complied() { complied_ = true; }
  void leave_force(const Segment& seg, const Vec3& p);
  void keep_alignment(const Segment& seg, const Mat3& R);
  // where a task sent now starts, in the scenario's frame (the last segment's end, or the pose held)
  bool live_start(int& last, Vec3& p, Mat3& R) const;

 private:
  bool shifting_ = false, complied_ = false;
};

}  // namespace opspace::servo
