// The robot's rigid-body model (pinocchio behind a pimpl: only model.cpp includes pinocchio) and
// the parameter evaluation level's quantities of it (controller/params/quantities.py is their
// test oracle: the same equations, evaluated by numpy and pinocchio's Python binding).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "opspace/types.hpp"

namespace opspace {

// One joint of a serial chain, as pinocchio's model holds it (robots/core_model.py reads these
// numbers off the Python model, so both ends compute on the same model to the last bit).
struct JointSpec {
  enum Type { RX, RY, RZ, REVOLUTE_UNALIGNED, PX, PY, PZ };
  Type type = RZ;
  Vec3 axis = Vec3::UnitZ();  // REVOLUTE_UNALIGNED only
  int parent = 0;             // pinocchio joint index (0: the universe)
  Mat3 R = Mat3::Identity();  // placement in the parent joint's frame
  Vec3 p = Vec3::Zero();
  double mass = 0.0;  // the body attached to the joint (all bodies appended to it, combined)
  Vec3 lever = Vec3::Zero();
  Mat3 inertia = Mat3::Zero();  // about the centre of mass
  std::string name;
};

struct FrameSpec {
  std::string name;
  int parent_joint = 0;
  Mat3 R = Mat3::Identity();  // placement in the parent joint's frame
  Vec3 p = Vec3::Zero();
};

struct ModelSpec {
  std::string name;
  std::vector<JointSpec> joints;  // in pinocchio's order (joint 1 first)
  std::vector<FrameSpec> frames;
  VecN armature;  // rotor inertia at the link side, Jm G^2
  Vec3 gravity = Vec3(0.0, 0.0, -9.81);
};

// the floor under det(J6 J6^T) in the manipulability gradient: it bounds the gradient at a
// singularity (|d log w / dq| <= |dJ| / sqrt(floor)) and is negligible elsewhere (the PUMA's
// J6 J6^T has eigenvalues 1e-3..4 away from its singularities)
constexpr double kManipulabilityFloor = 1e-8;

// Eigenvalue thresholds of Lambda^-1, relative to its largest eigenvalue (sec. 6).
struct SingularityPolicy {
  double s_hi = 2e-4;
  double s_lo = 2e-5;
  bool enabled = true;  // false: the plain inverse (to show what sec. 6 avoids)
};

// Everything the servo needs from one evaluation at q (controller/params/quantities.py's
// Coefficients, field for field).
struct Coefficients {
  int n = 0;
  VecN q;
  Vec3 p_WE;
  Mat3 R_WE;
  Mat6N J6;
  Mat6 Lambda6, P6;
  MatNP B6;
  MatN C6;
  Mat3 Lambda3, P3;
  MatNP B3;
  MatN C3;
  MatNP Bj;  // joint-space b = Bj [qd qd] + Cj [qd^2]
  MatN Cj;
  VecN g;
  MatN A, A_inv;
  double sigma_min6 = 0.0;
  int singular_dims6 = 0;
  // d log w6 / dq, w6 = sqrt(det(J6 J6^T + kManipulabilityFloor I)): the gradient of Yoshikawa's
  // kinematic manipulability, for the null-space task that keeps the arm away from singularities
  VecN grad_log_w6;
  bool has_derivatives = false;
  Mat6N dJ[kMaxJoints];  // dJ[i] = dJ6/dq_i
  MatN dg;               // dg/dq
};

struct ToolMotion {
  Vec3 p;  // the tool point, world
  Mat3 R;
  Vec3 v;  // its linear velocity, world axes
  Vec3 w;
};

class RobotModel {
 public:
  explicit RobotModel(const ModelSpec& spec);
  RobotModel(const RobotModel& other);  // the same model, its own workspace
  ~RobotModel();
  RobotModel& operator=(const RobotModel&) = delete;

  int nq() const;
  const std::string& name() const;
  bool has_frame(const std::string& name) const;
  int frame(const std::string& name) const;  // throws std::invalid_argument naming it
  int frame_parent_joint(int frame) const;
  void frame_placement_in_joint(int frame, Mat3& R, Vec3& p) const;
  // the length of the chain to ``frame``: every joint's offset from its parent and the frame's
  // from its joint (a point of the tool moves at most this times sum |qd|)
  double chain_length_m(int frame) const;
  // a point-like payload (a 1 cm sphere of mass_kg at com in the frame) on the frame's joint,
  // replacing the last one set (0 kg: none): what an identification found, or a configured load
  void set_payload(int frame, double mass_kg, const Vec3& com);

  // --- dynamics (the emulator) ------------------------------------------------------------
  // pinocchio's ABA (local convention, as its Python binding) with the tool wrench set last
  void aba(const VecN& q, const VecN& v, const VecN& tau, VecN& qdd);
  // forward kinematics at (q, v), then the frame's pose and world-aligned velocity
  void frame_motion(const VecN& q, const VecN& v, int frame, ToolMotion& out);
  // a wrench (force, moment) at the point p_W in world axes on the frame's joint, from the
  // kinematics of the last frame_motion (ABA's fext); zero clears it
  void set_frame_wrench(int frame, const Vec3& p_W, const Vec6& f_W);
  void clear_wrench();
  // world placements of two frames at q (forward kinematics once)
  void frame_placements(const VecN& q, int f1, int f2, Mat3& R1, Vec3& p1, Mat3& R2, Vec3& p2);
  double kinetic_energy(const VecN& q, const VecN& v);
  double potential_energy(const VecN& q);

  // --- quantities (the parameter evaluation level) -----------------------------------------
  void kinematics(const VecN& q, int frame, Vec3& p, Mat3& R, Mat6N& J);
  MatN mass_matrix(const VecN& q);
  // eq. 4, 5, 10-13, 23, 26 and sec. 6 at q for the operational point ``frame``
  void evaluate(const VecN& q, int frame, const SingularityPolicy& policy, bool derivatives, Coefficients& out);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// (Lambda, P, s_min / s_max, attenuated directions) from Lambda^-1 (sec. 6); ``blocks`` is the
// rows' split into blocks of 3 (6-D: position, orientation; 3-D: one)
template <int M>
void inverse_with_singularities(const Eigen::Matrix<double, M, M>& L_inv, const SingularityPolicy& policy,
                                Eigen::Matrix<double, M, M>& Lam, Eigen::Matrix<double, M, M>& P, double& s_ratio,
                                int& attenuated);

// the largest eigenvalue of a symmetric 3x3 matrix, closed form (the characteristic cubic)
double largest_eigenvalue_sym3(const Mat3& M);

}  // namespace opspace
